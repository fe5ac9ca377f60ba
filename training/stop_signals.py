"""The old path of :mod:`training.runs.stop_signals` (this name is that module: imports of
``training.stop_signals`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.runs.stop_signals")
sys.modules[__name__] = _module
