"""The old path of :mod:`training.trainers.rllib` (this name is that module: imports of
``training.train_rllib`` and its names keep working, and so does ``python -m training.train_rllib``)."""

import importlib
import runpy
import sys

# python -m training.train_rllib: the module run as python -m would run it
if __name__ == "__main__":
    runpy.run_module("training.trainers.rllib", run_name="__main__", alter_sys=True)
else:
    sys.modules[__name__] = importlib.import_module("training.trainers.rllib")
