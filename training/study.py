"""The old path of :mod:`training.evaluation.study` (this name is that module: imports of
``training.study`` and its names keep working, and so does ``python -m training.study``)."""

import importlib
import sys

_module = importlib.import_module("training.evaluation.study")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
