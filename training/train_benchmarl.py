"""The old path of :mod:`training.trainers.benchmarl` (this name is that module: imports of
``training.train_benchmarl`` and its names keep working, and so does ``python -m training.train_benchmarl``)."""

import importlib
import sys

_module = importlib.import_module("training.trainers.benchmarl")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
