"""The old path of :mod:`training.evaluation.gain_search` (this name is that module: imports of
``training.gain_search`` and its names keep working, and so does ``python -m training.gain_search``)."""

import importlib
import sys

_module = importlib.import_module("training.evaluation.gain_search")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
