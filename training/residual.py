"""The old path of :mod:`training.trainers.sb3.residual` (this name is that module: imports of
``training.residual`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.sb3.residual")
sys.modules[__name__] = _module
