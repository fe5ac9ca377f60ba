"""The old path of :mod:`training.trainers.rllib` (this name is that module: imports of
``training.train_rllib`` and its names keep working, and so does ``python -m training.train_rllib``)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.rllib")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
