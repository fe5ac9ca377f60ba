"""The old path of :mod:`training.trainers.sb3.mappo` (this name is that module: imports of
``training.mappo`` and its names keep working)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.sb3.mappo")
sys.modules[__name__] = _module
