import numpy as np
import pytest

from icwm.tokenizers import QuantileNormalizer


def test_maps_quantiles_to_unit_range_and_clips():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10_000, 3)) * [1.0, 5.0, 0.1] + [0.0, 2.0, -1.0]
    norm = QuantileNormalizer.fit(x)
    y = norm.normalize(x)
    assert y.min() == -1.0 and y.max() == 1.0
    # about 1% of each dim lies below q01 and is clipped to exactly -1
    assert np.allclose((y == -1.0).mean(axis=0), 0.01, atol=0.003)
    inside = (y > -1) & (y < 1)
    assert np.allclose(norm.denormalize(y)[inside], x[inside])


def test_binary_gripper_survives_even_when_one_value_dominates():
    n = 1000
    gripper = -np.ones(n)
    gripper[:5] = 1.0  # 0.5% closed: q01 == q99 == -1
    x = np.stack([np.linspace(-1, 1, n), gripper], axis=1)
    norm = QuantileNormalizer.fit(x)
    assert norm.low[1] == -1.0 and norm.high[1] == 1.0  # fell back to min/max
    y = norm.normalize(x)
    assert set(np.unique(y[:, 1])) == {-1.0, 1.0}
    # decoded values near a level snap back to it
    noisy = y + np.array([0.0, 0.3]) * np.sign(-y)
    assert np.array_equal(norm.denormalize(noisy)[:, 1], gripper)


def test_constant_dim_does_not_divide_by_zero():
    x = np.stack([np.linspace(0, 1, 50), np.full(50, 0.7)], axis=1)
    norm = QuantileNormalizer.fit(x)
    y = norm.normalize(x)
    assert np.isfinite(y).all() and np.all(y[:, 1] == 0.0)
    assert np.allclose(norm.denormalize(y)[:, 1], 0.7)


def test_dict_round_trip_and_bad_input():
    norm = QuantileNormalizer.fit(np.random.default_rng(1).normal(size=(100, 4)))
    again = QuantileNormalizer.from_dict(norm.to_dict())
    assert again == norm
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        norm.normalize(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="lacks"):
        QuantileNormalizer.from_dict({"low": [0.0]})
    with pytest.raises(ValueError, match="NaN"):
        QuantileNormalizer.fit(np.array([[0.0], [np.nan]]))


def test_fixed_range_ignores_quantiles_but_keeps_binary_levels():
    x = np.stack([np.linspace(-0.1, 0.1, 100), np.repeat([-1.0, 1.0], 50)], axis=1)
    norm = QuantileNormalizer.fit(x, fixed_range=(-1.0, 1.0))
    assert norm.low == (-1.0, -1.0) and norm.high == (1.0, 1.0)
    assert np.allclose(norm.normalize(x), x)
    assert norm.binary_levels == (None, (-1.0, 1.0))
