"""Paired comparisons: the two-way bootstrap of a paired difference and the exact McNemar test (against scipy)."""

import numpy as np
import pytest
from scipy.stats import binomtest, t, ttest_rel

from acot.eval.stats import holm, mcnemar_exact, paired_bootstrap, paired_over_seeds, student_t_two_sided_p


def test_identical_and_opposite_outcomes_have_degenerate_intervals():
    rng = np.random.default_rng(0)
    a = rng.random((3, 40)) < 0.5
    same = paired_bootstrap(a, a, resamples=500)
    assert same["mean"] == 0 and same["ci95"] == [0.0, 0.0] and (same["seeds"], same["configs"]) == (3, 40)
    ones = paired_bootstrap(np.ones((2, 10)), np.zeros((2, 10)), resamples=500)
    assert ones["mean"] == 1 and ones["ci95"] == [1.0, 1.0]


def test_one_seed_matches_the_normal_interval_of_a_mean_difference():
    rng = np.random.default_rng(1)
    a = (rng.random(4000) < 0.6).astype(float)
    b = np.where(rng.random(4000) < 0.8, a, 1 - a)  # correlated with a, as paired rollouts are
    d = a - b
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
    got = paired_bootstrap(a, b, resamples=4000, seed=3)
    assert got["mean"] == pytest.approx(d.mean())
    assert got["ci95"][0] == pytest.approx(d.mean() - half, abs=0.15 * half)
    assert got["ci95"][1] == pytest.approx(d.mean() + half, abs=0.15 * half)
    # Pairing matters: the same outcomes unpaired (b shuffled) give a wider interval.
    unpaired = paired_bootstrap(a, rng.permutation(b), resamples=4000, seed=3)
    assert np.diff(unpaired["ci95"])[0] > 1.3 * np.diff(got["ci95"])[0]


def test_configurations_are_resampled_within_their_task():
    # The difference is 1 on every configuration of task A and 0 on task B: resampling within tasks keeps each
    # task's share, so the mean cannot move; resampling across tasks can.
    a = np.array([1, 1, 1, 1, 0, 0, 0, 0], dtype=float)
    tasks = ["A"] * 4 + ["B"] * 4
    within = paired_bootstrap(a, np.zeros(8), strata=tasks, resamples=2000)
    assert within["ci95"] == [0.5, 0.5]
    across = paired_bootstrap(a, np.zeros(8), resamples=2000)
    assert across["ci95"][0] < 0.4 and across["ci95"][1] > 0.6


def test_seeds_are_a_source_of_variance():
    # Seed 0 always wins, seed 1 never: every configuration agrees, only the seeds differ.
    a = np.array([[1.0] * 20, [0.0] * 20])
    got = paired_bootstrap(a, np.zeros_like(a), resamples=2000)
    assert got["mean"] == 0.5 and got["ci95"] == [0.0, 1.0]
    assert paired_bootstrap(a[:1], np.zeros((1, 20)), resamples=100)["ci95"] == [1.0, 1.0]


def test_deterministic_and_bad_input_is_named():
    rng = np.random.default_rng(2)
    a, b = rng.random((2, 30)) < 0.5, rng.random((2, 30)) < 0.5
    assert paired_bootstrap(a, b, seed=7) == paired_bootstrap(a, b, seed=7)
    with pytest.raises(ValueError, match="same shape"):
        paired_bootstrap(a, b[:, :5])
    with pytest.raises(ValueError, match="strata must label each of the 30"):
        paired_bootstrap(a, b, strata=["x"] * 29)
    with pytest.raises(ValueError, match="at least one seed"):
        paired_bootstrap(np.zeros((1, 0)))


@pytest.mark.parametrize("a_only,b_only", [(0, 0), (0, 6), (7, 2), (15, 15), (3, 40), (120, 95)])
def test_mcnemar_exact_matches_scipy_binomtest(a_only, b_only):
    both, neither = 11, 5
    a = np.array([1] * a_only + [0] * b_only + [1] * both + [0] * neither)
    b = np.array([0] * a_only + [1] * b_only + [1] * both + [0] * neither)
    got = mcnemar_exact(a, b)
    assert (got["a_only"], got["b_only"]) == (a_only, b_only)
    n = a_only + b_only
    expected = 1.0 if n == 0 else binomtest(min(a_only, b_only), n, 0.5).pvalue
    assert got["p"] == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="same shape"):
        mcnemar_exact(a, b[:-1])


@pytest.mark.parametrize("df", [1, 2, 3, 4, 7, 12])
def test_student_t_p_matches_scipy(df):
    for stat in (0.0, 0.4, 1.0, 2.2, 4.303, 12.0, -3.0):
        assert student_t_two_sided_p(stat, df) == pytest.approx(2 * t.sf(abs(stat), df), abs=1e-12)


def test_paired_over_seeds_is_scipys_paired_t_test():
    a, b = [0.52, 0.61, 0.47], [0.44, 0.45, 0.49]
    got, ref = paired_over_seeds(a, b), ttest_rel(a, b)
    assert got["p"] == pytest.approx(ref.pvalue, rel=1e-12)
    assert got["mean"] == pytest.approx(np.mean(np.subtract(a, b)))
    half = t.ppf(0.975, 2) * np.std(np.subtract(a, b), ddof=1) / np.sqrt(3)
    assert got["ci95"] == pytest.approx([got["mean"] - half, got["mean"] + half], abs=1e-3)
    assert paired_over_seeds([0.5], [0.4])["p"] is None
    # Every seed's difference the same (here 2 of 150 each, up to rounding): no t; the exact sign-flip p.
    equal = paired_over_seeds([59 / 150, 88 / 150, 61 / 150], [57 / 150, 86 / 150, 59 / 150])
    assert equal["mean"] == pytest.approx(2 / 150) and equal["p"] == 2 / 2**3
    assert paired_over_seeds([0.3, 0.5], [0.3, 0.5])["p"] == 1.0
    with pytest.raises(ValueError, match="paired seeds"):
        paired_over_seeds([0.5, 0.6], [0.4])


def test_holm_adjusts_by_rank_and_keeps_order():
    # sorted p 0.01, 0.03, 0.04 of m = 3: 3 x 0.01, max(0.03, 2 x 0.03), max(0.06, 1 x 0.04)
    assert holm([0.04, None, 0.01, 0.03]) == pytest.approx([0.06, None, 0.03, 0.06])
    assert holm([0.5, 0.9]) == [1.0, 1.0]
