"""Command-line helpers shared by the training scripts (``train_ppo``, ``compare``,
``gain_search``)."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An argparse ``type`` for a whole number >= 1: ``int(text)``, or
    ``argparse.ArgumentTypeError`` for a smaller one (a non-integer fails in ``int``)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


positive_int.__name__ = "integer >= 1"  # argparse's "invalid <name> value" message
