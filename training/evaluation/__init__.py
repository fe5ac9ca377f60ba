"""Evaluation, statistics and comparison: everything that scores policies after (or beside)
training, for any trainer's runs.

- :mod:`~training.evaluation.episodes`: one policy on seeded episodes of a config (the functions
  this package's ``training.evaluation`` always had, re-exported here);
- :mod:`~training.evaluation.statistics`: IQM, bootstrap intervals, probability of improvement;
- :mod:`~training.evaluation.gains`: the tuned QP gains on disk; :mod:`~training.evaluation.gain_search`
  their search;
- :mod:`~training.evaluation.compare`: the comparison table (``python -m training.compare``);
- :mod:`~training.evaluation.study`: the whole benchmark (``python -m training.study``).

Nothing here imports a trainer: a run is read through :mod:`training.runs` and
:func:`training.policies.load_run`, and its row label comes from its record.
"""

from training.evaluation.episodes import (
    EVAL_ENV_SEED,
    EVAL_SEED,
    GAIN_SEARCH_SEED,
    STEADY_FROM_SECONDS,
    EpisodeResults,
    Suite,
    evaluate_policy_on,
    evaluation_suite,
    summarize_episodes,
)

__all__ = [
    "EVAL_ENV_SEED",
    "EVAL_SEED",
    "GAIN_SEARCH_SEED",
    "STEADY_FROM_SECONDS",
    "EpisodeResults",
    "Suite",
    "evaluate_policy_on",
    "evaluation_suite",
    "summarize_episodes",
]
