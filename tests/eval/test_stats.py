import math

import pytest

from icwm.eval.stats import rate, wilson_interval

Z2 = 1.959963984540054**2  # 3.841459


def test_zero_of_ten():
    # p = 0: centre = (z^2/20) / (1 + z^2/10), half = z/(1+z^2/10) * sqrt(z^2/400)
    # = centre, so low = 0 and high = 2 * centre = z^2 / (10 + z^2) = 3.8415/13.8415 = 0.27753
    low, high = wilson_interval(0, 10)
    assert low == 0.0
    assert high == pytest.approx(0.27753, abs=1e-5)


def test_ten_of_ten_mirrors_zero():
    # symmetric to 0/10: low = 10 / (10 + z^2) = 0.72247
    low, high = wilson_interval(10, 10)
    assert low == pytest.approx(0.72247, abs=1e-5)
    assert high == 1.0


def test_five_of_ten():
    # centre 0.5; half = z / 1.384146 * sqrt(0.025 + 3.841459/400) = 1.41601 * 0.186020
    # = 0.263406 -> [0.23659, 0.76341]
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.23659, abs=1e-5)
    assert high == pytest.approx(0.76341, abs=1e-5)


def test_one_of_fifty():
    # p = 0.02, n = 50: denom = 1 + z^2/50 = 1.076829; centre = (0.02 + z^2/100)/denom
    # = 0.0584146/1.076829 = 0.054247; half = z/denom * sqrt(0.0196/50 + z^2/10000)
    # = 1.820128 * sqrt(0.000392 + 0.000384146) = 1.820128 * 0.027859 = 0.050708
    low, high = wilson_interval(1, 50)
    assert low == pytest.approx(0.054247 - 0.050708, abs=2e-5)
    assert high == pytest.approx(0.054247 + 0.050708, abs=2e-5)


def test_interval_contains_rate_and_narrows_with_n():
    for k, n in [(3, 7), (30, 70), (300, 700)]:
        lo, hi = wilson_interval(k, n)
        assert lo < k / n < hi
    assert (wilson_interval(300, 700)[1] - wilson_interval(300, 700)[0]) < (
        wilson_interval(3, 7)[1] - wilson_interval(3, 7)[0]
    )
    assert math.isclose(Z2, 3.841459, rel_tol=1e-6)


def test_bad_counts_are_rejected_and_empty_is_uninformative():
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(11, 10)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    r = rate(5, 10)
    assert r.pct() == "50.0" and r.pct_ci() == "50.0 [23.7, 76.3]"
    assert rate(0, 0).pct_ci() == "-"


# --- clustered_difference: the paired, scene-clustered bootstrap -------------------------

from icwm.eval.stats import clustered_difference  # noqa: E402


def _runs(outcomes_per_run, keys=None):
    """[[0/1 per scene] per run] -> runs of (scene key, success)."""
    return [
        [(keys[j] if keys else j, bool(ok)) for j, ok in enumerate(run)] for run in outcomes_per_run
    ]


def test_difference_point_estimate_is_the_pooled_difference():
    a = _runs([[1, 1, 0, 1], [1, 0, 0, 1]])  # 5 / 8
    b = _runs([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # 3 / 12
    d = clustered_difference(a, b)
    assert d.diff == pytest.approx(5 / 8 - 3 / 12)
    assert (d.cells, d.runs) == (4, (2, 3))
    assert d.low <= d.diff <= d.high


def test_identical_models_differ_by_exactly_zero_in_every_draw():
    # Paired by scene: the same outcomes on the same scenes cancel in every draw. An
    # unpaired bootstrap (scenes drawn separately per model) would give a wide interval.
    run = [1, 0, 1, 1, 0, 0, 1, 0, 1, 1]
    d = clustered_difference(_runs([run]), _runs([run]))
    assert (d.diff, d.low, d.high) == (0.0, 0.0, 0.0)


def test_scenes_that_fail_for_every_seed_widen_the_interval():
    # 20 scenes met 5 times each (pooled into one run per model, so only the scenes are
    # resampled). A wins scenes 0-14 every time, B scenes 0-11: the 5 repeats add no
    # evidence, so the interval is that of 20 scenes, not of 100 episodes. Labelling every
    # episode its own scene (what independent episodes would mean) gives a narrower one.
    a = [(j, j < 15) for _ in range(5) for j in range(20)]
    b = [(j, j < 12) for _ in range(5) for j in range(20)]
    clustered = clustered_difference([a], [b], seed=1)
    iid = clustered_difference(
        [[((i, j), ok) for i, (j, ok) in enumerate(a)]],
        [[((i, j), ok) for i, (j, ok) in enumerate(b)]],
        seed=1,
    )
    assert clustered.diff == pytest.approx(0.15) == pytest.approx(iid.diff)
    assert clustered.cells == 20 and iid.cells == 100
    assert (clustered.high - clustered.low) > 1.8 * (iid.high - iid.low)
    # A is never worse on any scene, so no draw can favour B.
    assert clustered.low >= 0.0


def test_seed_to_seed_spread_widens_the_interval():
    # The same scenes, but the seeds disagree: resampling the runs must show it.
    steady = clustered_difference(_runs([[1, 1, 0, 0] * 5] * 4), _runs([[1, 0, 0, 0] * 5] * 4))
    noisy_a = _runs([[1, 1, 1, 1] * 5, [1, 1, 1, 0] * 5, [1, 0, 0, 0] * 5, [0, 0, 0, 0] * 5])
    noisy = clustered_difference(noisy_a, _runs([[1, 0, 0, 0] * 5] * 4))
    assert steady.diff == pytest.approx(noisy.diff) == pytest.approx(0.25)
    assert (noisy.high - noisy.low) > 1.5 * (steady.high - steady.low)


def test_difference_is_reproducible_and_formats_points():
    a, b = _runs([[1, 0, 1, 1, 0, 1]] * 2), _runs([[0, 0, 1, 0, 0, 1]] * 2)
    assert clustered_difference(a, b, seed=3) == clustered_difference(a, b, seed=3)
    text = clustered_difference(a, b).pct_ci()
    assert text.startswith("+33.3 [") and text.count("+") >= 2


def test_difference_refuses_what_cannot_be_compared():
    with pytest.raises(ValueError, match="at least one run"):
        clustered_difference([], _runs([[1]]))
    with pytest.raises(ValueError, match="share no scene"):
        clustered_difference(_runs([[1]], keys=["x"]), _runs([[1]], keys=["y"]))
