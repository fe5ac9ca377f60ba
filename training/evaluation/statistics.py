"""The comparison's statistics: pure functions on score matrices of tracking errors.

A policy's scores are a matrix ``(runs, episodes)``: one row per training seed (one row for a
deterministic policy such as the QP controller), one column per evaluation episode, each entry
that episode's mean tracking error (m/s; lower is better). Episodes are rliable's "tasks":
column ``j`` of every policy is the same episode (same seed, start and command), so two
policies' columns pair.

- :func:`iqm_interval`: the interquartile mean (25% trimmed mean over all entries,
  ``rliable.metrics.aggregate_iqm``) with a 95% stratified bootstrap CI
  (``rliable.library.get_interval_estimates``). The bootstrap resamples episodes *and*, within
  each resampled episode, runs (``task_bootstrap=True``): with runs alone, a deterministic
  policy's single row would always be resampled to itself and its CI would have zero width;
  resampling episodes makes the CI say how the number would move on another draw of episodes
  from the same distribution, which is the uncertainty every row of the table has.
- :func:`compare_with_reference`: against a reference policy (the tuned QP), paired by
  episode: the difference of the mean errors (policy minus reference, m/s; negative is better),
  the same relative to the reference's mean (``-0.3``: 30% below it), and the probability of
  improvement ``P(error of the policy < error of the reference)`` on the same episode (ties
  count one half) averaged over episodes, each with a 95% CI from one paired stratified
  bootstrap: every replicate draws episodes with replacement, the same draw for both policies
  (the pairing: episode-to-episode variation, which both share, cancels), then within each
  drawn episode each policy's runs with replacement, independently. "30% below the tuned QP,
  the CI of the difference excluding zero" reads ``relative.estimate <= -0.3`` and
  ``difference.high < 0``.
- :func:`performance_profile`: the fraction of (run, episode) entries with error at or below
  ``tau``, for a range of ``tau``, with 95% CIs (``rliable.library.create_performance_profile``).

Why not all of it through rliable (1.2.0): its bootstrap of a pair of score matrices
(``StratifiedIndependentBootstrap``, what its probability-of-improvement CIs use) resamples
runs only, never tasks, so the tuned QP against a one-seed run gets a zero-width CI (both have
one row), and its ``probability_of_improvement`` runs ``scipy.stats.mannwhitneyu`` per task
per replicate (about 20 ms a replicate for 25 episodes, 40 s for 2000). The paired bootstrap
here is the same stratified scheme as rliable's ``task_bootstrap=True``, for two policies at
once, vectorised. rliable is used where it fits: the IQM, its CI and the profiles.

Every function takes a ``seed`` and returns the same numbers for the same inputs: rliable's
``StratifiedBootstrap`` draws its indices from numpy's global legacy generator
(``np.random.choice``) whatever ``random_state`` it is given (and ``arch`` warns that
``random_state`` is deprecated), so that generator is seeded for the call and its state put
back after (:func:`_seeded_global_rng`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "CONFIDENCE",
    "DEFAULT_REPS",
    "Interval",
    "ReferenceComparison",
    "check_scores",
    "compare_with_reference",
    "fraction_at_or_below",
    "iqm",
    "iqm_interval",
    "performance_profile",
    "probability_of_improvement",
]

#: Coverage of every confidence interval.
CONFIDENCE = 0.95
#: Bootstrap replicates (rliable's default for performance profiles).
DEFAULT_REPS = 2000
# Replicates per block of the paired bootstrap: bounds its memory at about
# block * runs_x * runs_y * episodes booleans.
_BLOCK = 256


class Interval(NamedTuple):
    """A point estimate with the bounds of its confidence interval."""

    estimate: float
    low: float
    high: float


class ReferenceComparison(NamedTuple):
    """A policy against a reference on the same episodes (:func:`compare_with_reference`)."""

    difference: Interval  # mean error of the policy minus the reference's (m/s)
    relative: Interval  # difference / the reference's mean error
    improvement: Interval  # probability of improvement over the reference


def _rliable():
    """``(rliable.library, rliable.metrics)``; ``ImportError`` saying how to install it."""
    try:
        from rliable import library, metrics
    except ImportError as exc:
        raise ImportError(
            "the comparison's statistics need rliable (and pandas < 3, which its bootstrap "
            "package arch 7 needs): pip install 'cotransport-env[train]' "
            f"({type(exc).__name__}: {exc})"
        ) from exc
    return library, metrics


@contextlib.contextmanager
def _seeded_global_rng(seed: int):
    """numpy's global legacy generator seeded with ``seed`` inside, as it was outside."""
    # The legacy generator on purpose: it is the one rliable draws from.
    state = np.random.get_state()  # noqa: NPY002
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def check_scores(scores, name: str = "scores") -> np.ndarray:
    """``scores`` as a float matrix ``(runs, episodes)``; ``ValueError`` naming ``name`` for
    another shape, an empty one or a non-finite entry.

    >>> check_scores([[0.1, 0.2]]).shape
    (1, 2)
    >>> check_scores([0.1, 0.2])
    Traceback (most recent call last):
    ValueError: scores must be a (runs, episodes) matrix, got shape (2,)
    """
    a = np.asarray(scores, dtype=float)
    if a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"{name} must be a (runs, episodes) matrix, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite entries: {a[~np.isfinite(a)][:3].tolist()}")
    return a


def iqm(scores) -> float:
    """The interquartile mean of all entries (``rliable.metrics.aggregate_iqm``: the mean of
    the middle 50% of the flattened matrix, ``scipy.stats.trim_mean(x, 0.25)``).

    >>> iqm([[1.0, 2.0, 3.0, 100.0]])
    2.5
    """
    _, metrics = _rliable()
    return float(metrics.aggregate_iqm(check_scores(scores)))


def iqm_interval(scores, reps: int = DEFAULT_REPS, seed: int = 0) -> Interval:
    """:func:`iqm` with its 95% stratified bootstrap CI over runs and episodes
    (``rliable.library.get_interval_estimates`` with ``task_bootstrap=True``: see the module
    docstring), percentile method, ``reps`` replicates.

    >>> i = iqm_interval([[0.1, 0.2, 0.3, 0.4]], reps=200)
    >>> i.estimate, bool(0.1 <= i.low < i.estimate < i.high <= 0.4)
    (0.25, True)
    """
    library, metrics = _rliable()
    a = check_scores(scores)
    with _seeded_global_rng(seed):
        _, interval = library.get_interval_estimates(
            {"x": a},
            lambda s: np.array([_trimmed_mean(s)]),
            task_bootstrap=True,
            reps=reps,
            confidence_interval_size=CONFIDENCE,
        )
    estimate = float(metrics.aggregate_iqm(a))
    return Interval(estimate, float(interval["x"][0, 0]), float(interval["x"][1, 0]))


def _trimmed_mean(scores: np.ndarray) -> float:
    """``rliable.metrics.aggregate_iqm`` (``scipy.stats.trim_mean(scores, 0.25, axis=None)``:
    drop ``int(0.25 n)`` entries at each end of the sorted ones, average the rest), without
    scipy's per-call overhead: the bootstrap calls it ``reps`` times (2000 calls of scipy's
    took 0.9 s, most of ``compare --scenario all``)."""
    values = np.sort(scores, axis=None)
    cut = int(0.25 * values.size)
    return float(values[cut : values.size - cut].mean())


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Probability of improvement per replicate: ``x (R, nx, m)``, ``y (R, ny, m)`` -> ``(R,)``."""
    d = x[:, :, None, :] - y[:, None, :, :]  # (R, nx, ny, m)
    per_episode = (d < 0).mean(axis=(1, 2)) + 0.5 * (d == 0).mean(axis=(1, 2))
    return per_episode.mean(axis=1)


def probability_of_improvement(x, y) -> float:
    """``P(X < Y)`` for errors ``x (runs_x, episodes)`` and ``y (runs_y, episodes)``: per
    episode the fraction of pairs (run of X, run of Y) in which X's error is lower, ties
    counting one half, averaged over episodes. rliable's ``probability_of_improvement``
    counts higher scores as better; this is it on the negated errors.

    >>> probability_of_improvement([[0.1, 0.5, 0.2]], [[0.2, 0.4, 0.2]])  # (1 + 0 + 0.5) / 3
    0.5
    """
    x, y = _paired_scores(x, y)
    return float(_improvement(x[None], y[None])[0])


def _paired_scores(x, y, x_episodes=None, y_episodes=None):
    x, y = check_scores(x, "x"), check_scores(y, "y")
    if (x_episodes is None) != (y_episodes is None):
        raise ValueError("give the episodes of both x and y, or of neither")
    if x_episodes is not None:
        x_episodes, y_episodes = list(x_episodes), list(y_episodes)
        if len(x_episodes) != x.shape[1] or len(y_episodes) != y.shape[1]:
            raise ValueError(
                f"x has {x.shape[1]} episodes and {len(x_episodes)} episode ids, y has "
                f"{y.shape[1]} and {len(y_episodes)}"
            )
        if len(set(x_episodes)) != len(x_episodes) or sorted(x_episodes) != sorted(y_episodes):
            raise ValueError(
                "pairing by episode needs the same distinct episodes for both policies: "
                f"only x has {sorted(set(x_episodes) - set(y_episodes))[:5]}, only y "
                f"{sorted(set(y_episodes) - set(x_episodes))[:5]}"
            )
        y = y[:, [y_episodes.index(e) for e in x_episodes]]
    elif x.shape[1] != y.shape[1]:
        raise ValueError(
            f"x has {x.shape[1]} episodes and y {y.shape[1]}: a paired comparison needs the "
            "same episodes (column j of both the same episode)"
        )
    return x, y


def _percentile_interval(estimate: float, replicates: np.ndarray) -> Interval:
    alpha = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(replicates, [alpha, 100 - alpha])
    return Interval(float(estimate), float(low), float(high))


def compare_with_reference(
    x,
    y,
    reps: int = DEFAULT_REPS,
    seed: int = 0,
    x_episodes: Sequence | None = None,
    y_episodes: Sequence | None = None,
) -> ReferenceComparison:
    """Policy ``x`` against reference ``y`` (errors ``(runs, episodes)``), paired by episode
    (module docstring): the difference of the mean errors ``mean(x) - mean(y)``, the relative
    difference ``mean(x) / mean(y) - 1`` and :func:`probability_of_improvement`, each with its
    95% paired stratified bootstrap CI (percentile method, ``reps`` replicates).

    Columns pair as given, or, with ``x_episodes``/``y_episodes`` (an id per column, e.g. the
    episode seeds), by id; ``ValueError`` if the two have not the same episodes.

    >>> qp = [[0.010, 0.020, 0.015, 0.030]]
    >>> ppo = [[0.007, 0.014, 0.011, 0.020], [0.008, 0.013, 0.010, 0.022]]
    >>> c = compare_with_reference(ppo, qp, reps=500)
    >>> round(c.relative.estimate, 3), bool(c.difference.high < 0), c.improvement.estimate
    (-0.3, True, 1.0)
    """
    x, y = _paired_scores(x, y, x_episodes, y_episodes)
    if y.mean() <= 0:
        raise ValueError("the reference's mean error must be > 0 for a relative difference")
    rng = np.random.default_rng(seed)
    (nx, m), ny = x.shape, y.shape[0]
    diff, rel, poi = [], [], []
    for start in range(0, reps, _BLOCK):
        r = min(_BLOCK, reps - start)
        episodes = rng.integers(m, size=(r, 1, m))  # shared: the pairing
        xb = x[rng.integers(nx, size=(r, nx, m)), episodes]
        yb = y[rng.integers(ny, size=(r, ny, m)), episodes]
        mx, my = xb.mean(axis=(1, 2)), yb.mean(axis=(1, 2))
        diff.append(mx - my)
        rel.append(mx / my - 1)
        poi.append(_improvement(xb, yb))
    return ReferenceComparison(
        _percentile_interval(x.mean() - y.mean(), np.concatenate(diff)),
        _percentile_interval(x.mean() / y.mean() - 1, np.concatenate(rel)),
        _percentile_interval(_improvement(x[None], y[None])[0], np.concatenate(poi)),
    )


def fraction_at_or_below(scores, taus) -> np.ndarray:
    """For each ``tau``, the fraction of all entries of ``scores`` that are ``<= tau``.

    >>> fraction_at_or_below(np.array([[0.1, 0.2], [0.3, 0.4]]), [0.05, 0.2, 1.0]).tolist()
    [0.0, 0.5, 1.0]
    """
    s = np.asarray(scores, dtype=float).reshape(-1, 1)
    return (s <= np.asarray(taus, dtype=float).reshape(1, -1)).mean(axis=0)


def performance_profile(
    scores: Mapping[str, np.ndarray], taus, reps: int = DEFAULT_REPS, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per policy, :func:`fraction_at_or_below` at every ``tau`` and its 95% CI
    (``(2, len(taus))``: lower, upper) by the stratified bootstrap over runs and episodes
    (``rliable.library.create_performance_profile``, ``task_bootstrap=True``).

    rliable's own profile counts scores *above* tau (higher is better); for errors the
    fraction at or below tau is the one to read ("what fraction of episodes tracks within
    tau"), passed to it as ``custom_profile_func``.
    """
    library, _ = _rliable()
    checked = {k: check_scores(v, k) for k, v in scores.items()}
    taus = np.asarray(taus, dtype=float)
    with _seeded_global_rng(seed):
        profiles, cis = library.create_performance_profile(
            checked,
            taus,
            custom_profile_func=fraction_at_or_below,
            task_bootstrap=True,
            reps=reps,
            confidence_interval_size=CONFIDENCE,
        )
    return {k: np.asarray(v) for k, v in profiles.items()}, {
        k: np.asarray(v) for k, v in cis.items()
    }
