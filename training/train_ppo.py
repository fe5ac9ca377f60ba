"""The old path of :mod:`training.trainers.sb3.train` (this name is that module: imports of
``training.train_ppo`` and its names keep working, and so does ``python -m training.train_ppo``)."""

import importlib
import runpy
import sys

# python -m training.train_ppo: the module run as python -m would run it
if __name__ == "__main__":
    runpy.run_module("training.trainers.sb3.train", run_name="__main__", alter_sys=True)
else:
    sys.modules[__name__] = importlib.import_module("training.trainers.sb3.train")
