"""training.statistics against independent references: scipy's trimmed mean, a brute-force
pairwise count, rliable's own functions, and the coverage and width of its bootstrap CIs on
distributions whose answer is known."""

import numpy as np
import pytest
import scipy.stats
from rliable import library, metrics

from training import statistics as st


def _rng(seed=0):
    return np.random.default_rng(seed)


# ------------------------------------------------------------------------------------ IQM
@pytest.mark.parametrize("shape", [(1, 25), (3, 25), (5, 7), (2, 1), (1, 2), (4, 1), (3, 3)])
def test_iqm_is_the_25_percent_trimmed_mean_of_all_entries(shape):
    x = _rng(1).lognormal(-4, 1, size=shape)
    assert st.iqm(x) == pytest.approx(scipy.stats.trim_mean(x.ravel(), 0.25), rel=1e-12)
    # By hand: sort, drop floor(n / 4) from each end, average the rest.
    s = np.sort(x.ravel())
    cut = s.size // 4
    assert st.iqm(x) == pytest.approx(s[cut : s.size - cut].mean(), rel=1e-12)
    # The bootstrap's own copy (rliable's is slow per call) is rliable's.
    assert st._trimmed_mean(x) == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)


def test_iqm_interval_of_a_deterministic_policy_is_over_episodes():
    # One row (the QP controller): resampling runs alone would give a zero-width interval.
    x = _rng(2).exponential(0.01, size=(1, 25))
    i = st.iqm_interval(x, reps=300)
    assert i.estimate == pytest.approx(scipy.stats.trim_mean(x.ravel(), 0.25))
    assert i.low < i.estimate < i.high
    assert i.high - i.low > 0.2 * x.std()
    _, runs_only = library.get_interval_estimates(
        {"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=50
    )
    assert runs_only["x"][1, 0] - runs_only["x"][0, 0] == 0  # what task_bootstrap avoids


def test_iqm_interval_is_reproducible_and_leaves_the_global_generator_alone():
    x = _rng(3).exponential(size=(3, 20))
    np.random.seed(123)  # noqa: NPY002
    before = np.random.random()  # noqa: NPY002
    np.random.seed(123)  # noqa: NPY002
    a = st.iqm_interval(x, reps=200, seed=7)
    after = np.random.random()  # noqa: NPY002
    assert a == st.iqm_interval(x, reps=200, seed=7)
    assert a != st.iqm_interval(x, reps=200, seed=8)
    assert after == before


def test_iqm_interval_covers_the_true_iqm_at_about_95_percent():
    # Normal(mu, 1): the population IQM is mu. The CI width should match the spread of the
    # estimate across repeated experiments (2 * 1.96 standard deviations).
    mu, trials, covered, widths, estimates = 3.0, 50, 0, [], []
    rng = _rng(4)
    for k in range(trials):
        x = rng.normal(mu, 1.0, size=(2, 30))
        i = st.iqm_interval(x, reps=150, seed=k)
        covered += i.low <= mu <= i.high
        widths.append(i.high - i.low)
        estimates.append(i.estimate)
    assert 0.85 <= covered / trials <= 1.0, covered
    ratio = np.mean(widths) / (2 * 1.96 * np.std(estimates, ddof=1))
    assert 0.7 < ratio < 1.4, ratio


# ------------------------------------------------------------ probability of improvement
def _brute_force_improvement(x, y):
    per_episode = []
    for j in range(x.shape[1]):
        wins = [1.0 if a < b else 0.5 if a == b else 0.0 for a in x[:, j] for b in y[:, j]]
        per_episode.append(np.mean(wins))
    return float(np.mean(per_episode))


@pytest.mark.parametrize(("nx", "ny"), [(1, 1), (3, 1), (1, 4), (3, 5)])
def test_probability_of_improvement_is_the_pairwise_count(nx, ny):
    rng = _rng(nx * 10 + ny)
    x = rng.exponential(size=(nx, 12)).round(1)  # rounded: ties happen
    y = rng.exponential(size=(ny, 12)).round(1)
    expected = _brute_force_improvement(x, y)
    assert st.probability_of_improvement(x, y) == pytest.approx(expected, abs=1e-12)
    # rliable counts higher scores as better: the same on negated errors.
    ref = metrics.probability_of_improvement(-x, -y)
    assert st.probability_of_improvement(x, y) == pytest.approx(ref, abs=1e-12)
    assert st.probability_of_improvement(x, x) == 0.5
    flipped = st.probability_of_improvement(y, x)
    assert st.probability_of_improvement(x, y) + flipped == pytest.approx(1.0)


# ------------------------------------------------------------- comparison with the reference
def test_the_point_estimates_against_the_reference():
    rng = _rng(5)
    y = rng.exponential(0.01, size=(1, 20))
    x = y * 0.7 + rng.normal(0, 1e-4, size=(3, 20))
    c = st.compare_with_reference(x, y, reps=400)
    assert c.difference.estimate == pytest.approx(x.mean() - y.mean())
    assert c.relative.estimate == pytest.approx(x.mean() / y.mean() - 1)
    assert c.improvement.estimate == pytest.approx(_brute_force_improvement(x, y))
    for interval in c:
        assert interval.low <= interval.estimate <= interval.high
    # 30% below, and the difference's CI excludes zero: the reading the goal asks for.
    assert c.relative.estimate == pytest.approx(-0.3, abs=0.02) and c.difference.high < 0
    # The relative CI excludes zero with the absolute one (the same sign in every replicate).
    assert c.relative.high < 0


def test_pairing_by_episode_removes_the_spread_between_episodes():
    # Episodes differ a lot (a factor of 100), the policy is 1% better on every one: only a
    # paired comparison sees it; the CI of the difference excludes zero and is narrow.
    y = np.geomspace(1e-3, 1e-1, 30)[None]
    x = 0.99 * y
    c = st.compare_with_reference(x, y, reps=500)
    assert c.difference.high < 0
    assert c.relative.low == pytest.approx(-0.01) and c.relative.high == pytest.approx(-0.01)
    assert c.improvement == (1.0, 1.0, 1.0)
    # The unpaired view: the two means' own CIs overlap almost entirely.
    ix, iy = st.iqm_interval(x, reps=200), st.iqm_interval(y, reps=200)
    assert ix.high > iy.low and iy.high > ix.low


def test_episodes_are_paired_by_id_not_by_position():
    rng = _rng(6)
    y = rng.exponential(size=(1, 10))
    x = y * rng.uniform(0.5, 1.5, size=(2, 10))
    ids = list(range(100, 110))
    order = rng.permutation(10)
    shuffled_ids = [ids[k] for k in order]
    a = st.compare_with_reference(x, y, reps=300, x_episodes=ids, y_episodes=ids)
    b = st.compare_with_reference(x, y[:, order], reps=300, x_episodes=ids, y_episodes=shuffled_ids)
    assert a == b
    # Columns taken as they come pair the wrong episodes: a wider interval of the difference.
    misaligned = st.compare_with_reference(x, y[:, order], reps=300)
    width = a.difference.high - a.difference.low
    assert misaligned.difference.high - misaligned.difference.low > 1.5 * width
    with pytest.raises(ValueError, match="same distinct episodes"):
        st.compare_with_reference(x, y, x_episodes=ids, y_episodes=[*ids[:-1], 999])
    with pytest.raises(ValueError, match="same episodes"):
        st.compare_with_reference(x, y[:, :5])


def test_the_ci_of_the_difference_covers_the_true_difference():
    # Per episode a hard and an easy part shared by both policies (which pairing cancels),
    # plus each run's own noise; the true mean difference is 0.2.
    rng, trials, covered, widths, estimates = _rng(7), 80, 0, [], []
    for k in range(trials):
        episode = rng.normal(0, 3, size=30)
        y = (5 + episode + rng.normal(0, 0.5, size=30))[None]
        x = 4.8 + episode + rng.normal(0, 0.5, size=(2, 30))
        c = st.compare_with_reference(x, y, reps=300, seed=k)
        covered += c.difference.low <= -0.2 <= c.difference.high
        widths.append(c.difference.high - c.difference.low)
        estimates.append(c.difference.estimate)
    assert 0.85 <= covered / trials <= 1.0, covered
    # Not covering by being wide: the width matches the estimate's spread across experiments
    # (and the pairing removed the episodes' spread of 3, which would make it about 3 wide).
    ratio = np.mean(widths) / (2 * 1.96 * np.std(estimates, ddof=1))
    assert 0.7 < ratio < 1.4, ratio


def test_a_deterministic_pair_still_gets_an_interval_over_episodes():
    rng = _rng(8)
    y = rng.exponential(size=(1, 25))
    x = y * rng.uniform(0.6, 1.3, size=(1, 25))
    c = st.compare_with_reference(x, y, reps=400)
    assert c.difference.high - c.difference.low > 0
    assert c.improvement.high - c.improvement.low > 0


# ---------------------------------------------------------------------- performance profiles
def test_performance_profile_is_the_fraction_at_or_below_tau():
    rng = _rng(9)
    scores = {"a": rng.exponential(0.01, size=(3, 20)), "b": rng.exponential(0.1, size=(1, 20))}
    taus = np.geomspace(1e-4, 1.0, 25)
    profiles, cis = st.performance_profile(scores, taus, reps=200)
    for name, s in scores.items():
        direct = [np.mean(s <= tau) for tau in taus]
        np.testing.assert_allclose(profiles[name], direct)
        assert cis[name].shape == (2, len(taus))
        assert (cis[name][0] <= profiles[name] + 1e-12).all()
        assert (profiles[name] <= cis[name][1] + 1e-12).all()
        # rliable's own (higher is better) profile of the negated errors at -tau counts the
        # errors strictly below tau: the same where no error equals a tau.
        own, _ = library.create_performance_profile({name: -s}, -taus, reps=10)
        np.testing.assert_allclose(own[name], profiles[name])
    assert profiles["a"][10] > profiles["b"][10]


def test_bad_score_matrices_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"x must be a \(runs, episodes\) matrix"):
        st.compare_with_reference(np.ones(3), np.ones((1, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        st.iqm_interval([[0.1, np.nan]])
    with pytest.raises(ValueError, match="matrix"):
        st.iqm(np.ones((0, 3)))


def test_the_paired_bootstrap_is_a_95_percent_interval():
    """The level itself, against the analytic quantile: one run each and many episodes, so the
    paired bootstrap of the mean difference is the bootstrap of a mean, whose percentile
    interval is ``mean +- z_0.975 sd / sqrt(m)`` up to the replicates' noise (about 1% here).
    A 90% interval is 16% narrower (1.645 / 1.96) and fails; so does a 99% one (+31%)."""
    from scipy.stats import norm

    rng = np.random.default_rng(11)
    m = 2000
    y = rng.normal(1.0, 0.2, size=(1, m))
    x = y + rng.normal(-0.05, 0.3, size=(1, m))
    c = st.compare_with_reference(x, y, reps=10_000, seed=3)
    d = (x - y)[0]
    analytic = 2 * norm.ppf(0.975) * d.std(ddof=0) / np.sqrt(m)
    ratio = (c.difference.high - c.difference.low) / analytic
    assert 0.96 < ratio < 1.04, ratio
    center = (c.difference.high + c.difference.low) / 2
    assert abs(center - d.mean()) < 0.05 * analytic
    assert st.CONFIDENCE == 0.95
