"""Convert a run folder of the old format (SB3 zips and pickles) into data files.

    python -m training.convert_run RUN_DIR [--out DIR]

**Trusted input only**: this unpickles the run's ``best_model.zip``/``final_model.zip`` and
``vecnormalize*.pkl``, which can run any code. Convert only your own runs (or runs from someone
you trust); the result is safe to share and load: ``policy_<tag>.npz``,
``normalization_<tag>.npz`` (both with the ``export_stamp`` that pairs them, from the zip's
``num_timesteps``) and a format-1 ``args.json`` (see ``training.runs``).

Without ``--out`` the safe files are written into RUN_DIR beside the old ones (the zips and
pickles stay, for ``train_ppo --resume``); ``args.json`` is replaced by the new record, which
keeps the old one under ``conversion.original_record``. With ``--out DIR`` (a new or empty
folder) DIR receives the safe files and the run's data files (``train_summary.json``,
``eval_log.csv``, ``evaluations.npz``) and no code. Every policy present is converted
(``best`` and, if ``final_model.zip`` exists, ``final``), each checked against SB3's own
``predict`` on random inputs before anything is written.

Old records hold the env config as ``repr`` strings; the config is rebuilt from those values
(literals, and the command as ``ClassName(arg=literal, ...)`` of a built-in family, parsed,
never evaluated) and checked to give the same strings again. Old runs were trained on
``CoTransport-v0``; fields that did not exist then take their v0 values
(``cotransport_env.config.V0_OVERRIDES``), and the record says ``"env_id": "CoTransport-v0"``,
which ``load_run`` accepts only when told (``allow_env_id="CoTransport-v0"``).
"""

from __future__ import annotations

import argparse
import ast
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np

from training import runs
from training.trainers.sb3.checks import LABELS
from training.trainers.sb3.export import export_policy

DATA_FILES = ("train_summary.json", "eval_log.csv", "evaluations.npz")
SOURCES = {
    "best": ("best_model.zip", "vecnormalize_best.pkl"),
    "final": ("final_model.zip", "vecnormalize.pkl"),
}
# Probe inputs for the check against SB3 (normalised observations lie in [-clip, clip]).
N_PROBES = 256
TOLERANCE = 1e-5


def _literal(text: str, field: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        raise ValueError(f"env_config.{field} = {text!r} is not a literal") from None


def _command_from_repr(text: str):
    """``CircleCommand(speed=(0.5, 1.0), radius=(1.5, 5.0))`` -> that instance, or a family
    name. Only built-in families and literal keyword arguments (nothing is evaluated)."""
    from cotransport_env.commands import COMMANDS

    try:
        node = ast.parse(text, mode="eval").body
    except SyntaxError:
        raise ValueError(f"env_config.command = {text!r} cannot be parsed") from None
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    by_class = {cls.__name__: cls for cls in COMMANDS.values()}
    if not (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in by_class
        and not node.args
    ):
        raise ValueError(
            f"env_config.command = {text!r} is not a built-in command family "
            f"{sorted(by_class)} with keyword arguments"
        )
    try:
        kwargs = {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords}
    except ValueError:
        raise ValueError(f"env_config.command = {text!r} has non-literal arguments") from None
    return by_class[node.func.id](**kwargs)


def config_from_old_record(env_config: dict):
    """The ``TransportConfig`` of an old record's ``env_config`` (``repr`` strings), and the
    list of fields the record did not have (given their v0 values or today's defaults)."""
    from cotransport_env import TransportConfig
    from cotransport_env.config import V0_OVERRIDES

    if not isinstance(env_config, dict):
        raise ValueError("env_config must be a JSON object of repr strings")
    names = set(TransportConfig.field_names())
    unknown = sorted(set(env_config) - names)
    if unknown:
        raise ValueError(f"env_config has fields this version does not know: {unknown}")
    kwargs = {}
    for name, text in env_config.items():
        if not isinstance(text, str):
            raise ValueError(f"env_config.{name} must be a repr string, got {text!r}")
        kwargs[name] = _command_from_repr(text) if name == "command" else _literal(text, name)
    absent = sorted(names - set(env_config))
    for name in absent:
        if name in V0_OVERRIDES:
            kwargs[name] = V0_OVERRIDES[name]
    config = TransportConfig.from_kwargs(**kwargs)
    # An old record does not say which knobs were given: as for any record without
    # knobs_given, a knob at its scenario's value follows the scenario.
    record = config.to_record()
    del record["knobs_given"]
    config = TransportConfig.from_record(record)
    rebuilt = {k: repr(v) for k, v in config.to_kwargs().items()}
    differ = sorted(k for k, text in env_config.items() if rebuilt[k] != text)
    if differ:
        raise ValueError(
            "the rebuilt config does not give the recorded values back: "
            + ", ".join(f"{k}: {env_config[k]!r} -> {rebuilt[k]!r}" for k in differ)
        )
    return config, absent


def _load_trusted(run_dir: Path, tag: str):
    """PPO model and VecNormalize of one tag (unpickles: trusted input), or None."""
    model_name, stats_name = SOURCES[tag]
    model_path, stats_path = run_dir / model_name, run_dir / stats_name
    if not model_path.is_file():
        return None
    if not stats_path.is_file():
        raise ValueError(f"{stats_path} is missing (the statistics saved with {model_path.name})")
    from stable_baselines3 import PPO

    model = PPO.load(str(model_path), device="cpu")
    with open(stats_path, "rb") as f:
        vecnormalize = pickle.load(f)
    return model, vecnormalize


def _check_against_sb3(model, vecnormalize, actor, normalize, seed: int = 0) -> float:
    """Largest difference between the numpy actor and SB3's predict on random inputs."""
    rng = np.random.default_rng(seed)
    size = actor.obs_size
    raw = rng.normal(size=(N_PROBES, size)) * 3.0
    if vecnormalize is not None and vecnormalize.norm_obs:
        scale = np.sqrt(vecnormalize.obs_rms.var + vecnormalize.epsilon)
        raw = vecnormalize.obs_rms.mean + raw * scale
        ref_in = vecnormalize.normalize_obs(raw)
    else:
        ref_in = raw.astype(np.float32)
    ref, _ = model.predict(ref_in, deterministic=True)
    ours = actor.act(normalize(raw), deterministic=True)
    return float(np.max(np.abs(ours - ref)))


def convert_run(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Convert ``run_dir`` (old format) into data files in ``out`` (default: in place).
    Returns the folder written. ``ValueError`` for a run already in format 1, a missing or
    corrupt file, or a config that cannot be rebuilt exactly."""
    import cotransport_env

    run_dir = Path(run_dir)
    old, record_path = runs.read_record_json(run_dir)
    if "format_version" in old:
        raise ValueError(f"{record_path} is already format {old['format_version']}: nothing to do")
    try:
        args, hp = dict(old["args"]), dict(old["hyperparameters"])
        mode = args["mode"]
        config, absent = config_from_old_record(old["env_config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{record_path}: cannot rebuild the run's config: {exc}") from None

    loaded = {tag: _load_trusted(run_dir, tag) for tag in runs.TAGS}
    loaded = {tag: v for tag, v in loaded.items() if v is not None}
    if "best" not in loaded:
        raise ValueError(f"{run_dir / SOURCES['best'][0]} is missing: nothing to convert")

    out_dir = run_dir if out is None else Path(out)
    if out is not None:
        if out_dir.resolve() == run_dir.resolve():
            out_dir = run_dir
        elif out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise ValueError(f"--out {out_dir} exists and is not an empty folder")
    # Everything is written to a staging folder first, checked, then moved in.
    absolute = out_dir.resolve()
    stage = absolute.parent / f".{absolute.name}.convert-tmp"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    try:
        checks = {}
        for tag, (model, vecnormalize) in loaded.items():
            export_policy(model, vecnormalize, stage, tag)
            actor = runs.read_policy(stage, tag)
            normalize = runs.read_normalization(stage, tag)
            runs.check_same_export(stage, tag, actor, normalize)
            checks[tag] = err = _check_against_sb3(model, vecnormalize, actor, normalize)
            if not err <= TOLERANCE:
                raise ValueError(f"{tag}: the numpy policy differs from SB3's by {err:.3g}")
        obs_size = runs.read_policy(stage, "best").obs_size
        record = runs.make_record(
            mode=mode,
            config=config,
            args=args,
            hyperparameters=hp,
            gains=old.get("gains"),
            observe_others=bool(args.get("observe_others", False)),
            residual_scale=hp.get("residual_scale"),
            env_id=runs.OLD_FORMAT_ENV_ID,
            label=LABELS[mode],
            group_name=mode,
            # what the old run used, from its seed and hyperparameters (the rule of records
            # written before seeds_used)
            seeds_used=runs.seeds_used({"args": args, "hyperparameters": hp}),
            package_version=None,  # the old record did not say
            conversion={
                "tool": "python -m training.convert_run",
                "from_format": 0,
                "package_version": cotransport_env.__version__,
                "policies": sorted(loaded),
                "max_abs_difference_to_sb3": checks,
                "fields_absent_from_the_old_record": absent,
                "original_record": old,
            },
        )
        if record["obs_size"] != obs_size:
            raise ValueError(
                f"the network takes {obs_size} inputs, the recorded config and mode give "
                f"{record['obs_size']}"
            )
        runs.write_record(stage, record)
        if out_dir != run_dir:
            for name in DATA_FILES:
                if (run_dir / name).is_file():
                    shutil.copy2(run_dir / name, stage / name)
        out_dir.mkdir(parents=True, exist_ok=True)
        # args.json last: a reader finds the new record only once the policies are there.
        names = sorted(p.name for p in stage.iterdir() if p.name != runs.RECORD_NAME)
        for name in [*names, runs.RECORD_NAME]:
            (stage / name).replace(out_dir / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return out_dir


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Trusted input only: this unpickles the run's SB3 zips and VecNormalize pickles.",
    )
    parser.add_argument("run_dir", type=Path, help="an old-format training run folder")
    parser.add_argument(
        "--out", type=Path, default=None, help="new or empty folder (default: convert in place)"
    )
    args = parser.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # SB3's pickled-schedule warnings
        try:
            out = convert_run(args.run_dir, args.out)
        except ValueError as exc:
            parser.exit(2, f"convert_run: error: {exc}\n")
    print(out)
    return out


if __name__ == "__main__":
    main()
