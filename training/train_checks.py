"""The old path of :mod:`training.trainers.sb3.checks` (this name is that module: imports of
``training.train_checks`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.sb3.checks")
sys.modules[__name__] = _module
