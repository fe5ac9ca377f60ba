"""``python -m training.evaluation.study`` (and ``python -m training.study``)."""

from training.evaluation.study import cli

cli()
