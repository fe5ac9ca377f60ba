"""The old path of :mod:`training.evaluation.statistics` (this name is that module: imports of
``training.statistics`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.evaluation.statistics")
sys.modules[__name__] = _module
