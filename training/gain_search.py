"""The old path of :mod:`training.evaluation.gain_search` (this name is that module: imports of
``training.gain_search`` and its names keep working, and so does ``python -m training.gain_search``)."""

import importlib
import runpy
import sys

# python -m training.gain_search: the module run as python -m would run it
if __name__ == "__main__":
    runpy.run_module("training.evaluation.gain_search", run_name="__main__", alter_sys=True)
else:
    sys.modules[__name__] = importlib.import_module("training.evaluation.gain_search")
