"""What every trainer adapter shares: the seed range, the env config from the command line,
the check that an optional library is installed, what a diverged training raises.
Trainer-specific code stays in its adapter."""

from __future__ import annotations

import importlib.util
import json

#: The largest training seed (every library takes a 31-bit seed).
MAX_SEED = 2**31 - 1
#: The exit status of a training that diverged (:class:`TrainingDiverged`); a stop by a
#: signal exits 128 + the signal number (``training.runs.stop_signals``).
EXIT_DIVERGED = 1


class TrainingDiverged(RuntimeError):
    """Training produced non-finite weights or actions: the run folder keeps what its
    evaluations exported (``policy_best.npz``, if one ran), no final policy, and
    ``train_summary.json`` says ``"diverged": true`` (``compare`` marks the row)."""


def have_module(name: str) -> bool:
    """Whether ``name`` can be imported (found, not imported)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a parent package missing, or a broken spec
        return False


def env_config(args):
    """The run's ``TransportConfig``: ``--control-dt`` and ``--scenario`` plus
    ``--env-kwargs``. ``ValueError`` names what is wrong (bad JSON, an unknown field,
    control_dt or scenario given twice, a bad value). ``args``: any object with
    ``env_kwargs`` (JSON text or a dict), ``control_dt`` and ``scenario``."""
    from cotransport_env import TransportConfig
    from cotransport_env.commands import VelocityCommand

    text = args.env_kwargs
    try:
        extra = json.loads(text) if isinstance(text, str) else text
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs must be a JSON object, got {text!r} ({exc})") from None
    if not isinstance(extra, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {text!r}")
    names = TransportConfig.field_names()
    unknown = sorted(set(extra) - set(names))
    if unknown:
        raise ValueError(
            f"--env-kwargs: unknown TransportConfig field(s) {unknown}; valid: {list(names)}"
        )
    for name in ("control_dt", "scenario"):
        if name in extra:
            option = "--" + name.replace("_", "-")
            raise ValueError(
                f"--env-kwargs must not set {name}: give it with {option} (got {option} "
                f"{getattr(args, name)} and {name}={extra[name]!r})"
            )
    if isinstance(extra.get("command"), dict):  # a command record, as args.json holds it
        extra["command"] = VelocityCommand.from_record(extra["command"])
    try:
        return TransportConfig.from_kwargs(
            control_dt=args.control_dt, scenario=args.scenario, **extra
        )
    except TypeError as exc:
        raise ValueError(f"env config: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"env config: {exc}") from None
