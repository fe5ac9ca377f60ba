"""The old path of :mod:`training.evaluation.gains` (this name is that module: imports of
``training.gains`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.evaluation.gains")
sys.modules[__name__] = _module
