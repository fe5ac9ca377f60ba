"""The old path of :mod:`training.evaluation.study` (this name is that module: imports of
``training.study`` and its names keep working, and so does ``python -m training.study``)."""

import importlib
import runpy
import sys

# python -m training.study: the module run as python -m would run it
if __name__ == "__main__":
    runpy.run_module("training.evaluation.study", run_name="__main__", alter_sys=True)
else:
    sys.modules[__name__] = importlib.import_module("training.evaluation.study")
