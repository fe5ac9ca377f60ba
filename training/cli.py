"""Checks of command-line input shared by the training scripts (``train_ppo``, ``compare``,
``gain_search``): argparse types, numbers and the JSON files an option names."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def positive_int(text: str) -> int:
    """An argparse ``type`` for a whole number >= 1: ``int(text)``, or
    ``argparse.ArgumentTypeError`` for a smaller one (a non-integer fails in ``int``).

    >>> positive_int("3")
    3
    >>> positive_int("0")
    Traceback (most recent call last):
    argparse.ArgumentTypeError: must be an integer >= 1, got 0
    """
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


positive_int.__name__ = "integer >= 1"  # argparse's "invalid <name> value" message


def finite_number(name: str, value, low=None, high=None, low_open=False) -> float:
    """``value`` as a float if it is a finite number (not a bool) within ``[low, high]``
    (``(low, high]`` with ``low_open``; either bound ``None`` for none), else ``ValueError``
    naming ``name``, the bounds and the value.

    >>> finite_number("gamma", 1, 0, 1, low_open=True)
    1.0
    >>> finite_number("learning_rate", 0.0, 0, low_open=True)
    Traceback (most recent call last):
    ValueError: learning_rate must be a finite number > 0, got 0.0
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    ok = math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low}"
        hi = "" if high is None else f"<= {high}"
        bounds = " and ".join(b for b in (lo, hi) if b)
        raise ValueError(f"{name} must be a finite number{' ' + bounds if bounds else ''}, got {value!r}")  # fmt: skip
    return value


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in the file ``path``; ``ValueError`` starting with ``what`` (e.g. the
    option that named the file) for a missing file, one that is not JSON and JSON that is
    not an object.

    >>> read_json_object(Path("no/such/file.json"), "--config")
    Traceback (most recent call last):
    ValueError: --config: no such file no/such/file.json
    """
    if not path.is_file():
        raise ValueError(f"{what}: no such file {path}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what}: cannot read {path} as JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what}: {path} must hold a JSON object, got {type(data).__name__}")
    return data


def add_dataclass_options(parser: argparse.ArgumentParser, cls, convert) -> None:
    """One ``--flag-name`` per field of the dataclass ``cls`` (``help`` and optional
    ``choices`` in the field's metadata): a bool default is an on/off pair
    (``BooleanOptionalAction``), any other field takes ``convert(field)`` as its argparse
    ``type`` and shows its default in the help. ``train_ppo`` and ``train_benchmarl`` build
    their parsers from their ``Args`` this way."""
    import dataclasses

    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f.metadata["help"])  # fmt: skip
            continue
        kwargs = {"choices": f.metadata["choices"]} if "choices" in f.metadata else {}
        parser.add_argument(flag, type=convert(f), default=f.default, **kwargs,
                            help=f"{f.metadata['help']} (default: {f.default})")  # fmt: skip
