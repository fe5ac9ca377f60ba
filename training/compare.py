"""The old path of :mod:`training.evaluation.compare` (this name is that module: imports of
``training.compare`` and its names keep working, and so does ``python -m training.compare``)."""

import importlib
import runpy
import sys

# python -m training.compare: the module run as python -m would run it
if __name__ == "__main__":
    runpy.run_module("training.evaluation.compare", run_name="__main__", alter_sys=True)
else:
    sys.modules[__name__] = importlib.import_module("training.evaluation.compare")
