"""``--overwrite``'s rule, one for every trainer: only a folder that a run of the same trainer
wrote is emptied (its record names the trainer; nothing in it but what a run writes), and never
one holding the run's own inputs or the working directory."""

from __future__ import annotations

import contextlib
import json
import re
from pathlib import Path

from training.runs.record import MODES, read_record

CHECKPOINT_RE = re.compile(r"rl_model_(\d+)_steps\.zip")
# What a run writes into its folder: ``--overwrite`` empties a folder holding nothing else.
RUN_FILES = frozenset({
    "args.json", "train_summary.json", "evaluations.npz", "eval_log.csv", "final_model.zip",
    "best_model.zip", "vecnormalize.pkl", "vecnormalize_best.pkl", "policy_best.npz",
    "policy_final.npz", "normalization_best.npz", "normalization_final.npz",
})  # fmt: skip
CHECKPOINT_FILE_RE = re.compile(r"rl_model_(?:vecnormalize_)?(\d+)_steps\.(?:zip|pkl)")
TENSORBOARD_DIR_RE = re.compile(r"PPO_\d+")
TENSORBOARD_FILE_RE = re.compile(r"events\.out\.tfevents\..+")
# training.runs.atomic_writer's temporary files (left behind only by a killed process).
TEMP_FILE_RE = re.compile(r"\..+\.\d+\.[0-9a-f]{8}\.tmp")
# Keys of an old-format run record (before format_version) that train_ppo wrote.
OLD_RECORD_KEYS = frozenset({"args", "hyperparameters", "env_config"})
OLD_RECORD_OPTIONAL_KEYS = frozenset({"gains", "resumed_from"})


def _old_format_record(path: Path) -> bool:
    """Whether ``path`` is an ``args.json`` of the old format (before ``format_version``) as
    train_ppo wrote it: the keys args, hyperparameters, env_config (and gains)."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return (
        isinstance(record, dict)
        and OLD_RECORD_KEYS <= set(record) <= OLD_RECORD_KEYS | OLD_RECORD_OPTIONAL_KEYS
        and all(isinstance(record[k], dict) for k in OLD_RECORD_KEYS)
        and record["args"].get("mode") in MODES
    )


def _foreign_files(out: Path, own_dirs: tuple[str, ...] = ()) -> list[str]:
    """The entries of ``out`` that a training run does not write (relative paths).
    ``own_dirs``: top-level folders of another trainer's own layout (``train_rllib``'s
    ``rllib_checkpoint``), accepted without looking into them."""
    foreign = []

    def allowed(path: Path, parts: tuple[str, ...]) -> bool:
        name = parts[-1]
        if TEMP_FILE_RE.fullmatch(name) and not path.is_dir():
            return True
        if len(parts) == 1:
            if path.is_dir() and not path.is_symlink():
                return name in ("checkpoints", "tb", *own_dirs)
            return name in RUN_FILES
        if parts[0] == "checkpoints":
            return (
                len(parts) == 2 and bool(CHECKPOINT_FILE_RE.fullmatch(name)) and not path.is_dir()
            )
        if parts[0] == "tb":
            if len(parts) == 2:
                return bool(TENSORBOARD_DIR_RE.fullmatch(name)) and path.is_dir()
            return len(parts) == 3 and bool(TENSORBOARD_FILE_RE.fullmatch(name))
        return False

    def walk(folder: Path, prefix: tuple[str, ...]) -> None:
        for path in sorted(folder.iterdir()):
            parts = (*prefix, path.name)
            if not allowed(path, parts):
                foreign.append("/".join(parts) + ("/" if path.is_dir() else ""))
            elif path.is_dir() and not path.is_symlink() and parts[0] not in own_dirs:
                walk(path, parts)

    walk(out, ())
    return foreign


def check_overwritable(
    out: Path,
    inputs: list[tuple[str, Path]],
    trainer: str = "sb3",
    own_dirs: tuple[str, ...] = (),
) -> None:
    """``--overwrite`` empties only a folder this trainer wrote (a run record whose
    ``trainer`` is ``trainer``, ``"sb3"`` for train_ppo's, which may have none; nothing a run
    does not write but the folders ``own_dirs``), and never one holding the run's own inputs
    or the working directory. train_ppo, train_rllib and train_benchmarl all check here."""
    resolved = out.resolve()
    if Path.cwd().resolve().is_relative_to(resolved):
        raise ValueError(f"--overwrite: {out} contains the working directory")
    for what, path in inputs:
        if path is not None and Path(path).resolve().is_relative_to(resolved):
            raise ValueError(
                f"--overwrite would delete {what} {path}: it lies inside --out {out}, which "
                "--overwrite empties; move it out of the run folder first"
            )
    path = out / "args.json"
    try:
        record = read_record(out)
    except ValueError as exc:
        if not _old_format_record(path):
            reason = str(exc)
            with contextlib.suppress(OSError, UnicodeDecodeError, json.JSONDecodeError):
                record = json.loads(path.read_text(encoding="utf-8"))
                if not (isinstance(record, dict) and "format_version" in record):
                    reason = (
                        f"{path} is neither a run record (format_version) nor one of the old "
                        f"format (keys {sorted(OLD_RECORD_KEYS)})"
                    )
            raise ValueError(
                f"--overwrite: {out} is not a training run folder ({reason}); refusing to empty it"
            ) from None
    else:
        found = record.get("trainer") or "sb3"
        if found != trainer:
            raise ValueError(
                f"--overwrite: {out} holds a run of trainer {found!r}, not one this command "
                f"({trainer!r}) wrote; refusing to empty it"
            )
    foreign = _foreign_files(out, own_dirs)
    if foreign:
        shown = ", ".join(foreign[:10]) + (f" and {len(foreign) - 10} more" if len(foreign) > 10 else "")  # fmt: skip
        raise ValueError(
            f"--overwrite: {out} holds files a training run does not write: {shown}; refusing "
            "to empty it (move them elsewhere, or delete them, first)"
        )
