"""The old path of :mod:`training.evaluation.compare` (this name is that module: imports of
``training.compare`` and its names keep working, and so does ``python -m training.compare``)."""

import importlib
import sys

_module = importlib.import_module("training.evaluation.compare")

if __name__ == "__main__":
    _module.cli()
else:
    sys.modules[__name__] = _module
