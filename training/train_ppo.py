"""The old path of :mod:`training.trainers.sb3.train` (this name is that module: imports of
``training.train_ppo`` and its names keep working, and so does ``python -m training.train_ppo``)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.sb3.train")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
