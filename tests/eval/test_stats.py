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
