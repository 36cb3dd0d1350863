"""The azimuth probe and silhouettes on synthetic Psi(T) with known structure."""

import numpy as np
import pytest

from icwm.analysis.angle_probe import (
    CHANCE_ERROR_DEG,
    angular_error_deg,
    fit_angle_probe,
    shuffled_control,
    silhouette_per_view,
)
from icwm.envs.psi import HELDOUT_AZIMUTHS, TRAIN_AZIMUTHS


def synthetic_states(azimuths, per_view, rng, noise=0.0, d=32):
    """Psi that is a fixed random linear map of (sin, cos) of the azimuth, plus noise."""
    mix = np.random.default_rng(123).normal(size=(2, d))
    az = np.repeat(np.asarray(azimuths, float), per_view)
    a = np.radians(az)
    x = np.stack([np.sin(a), np.cos(a)], 1) @ mix + noise * rng.normal(size=(len(az), d))
    return x, az


def test_probe_reads_an_exactly_encoded_angle_on_unseen_views():
    rng = np.random.default_rng(0)
    x_fit, az_fit = synthetic_states(TRAIN_AZIMUTHS, 20, rng)
    x_test, az_test = synthetic_states(HELDOUT_AZIMUTHS, 20, rng)
    probe = fit_angle_probe(x_fit, az_fit, ridge=1e-6)
    err = angular_error_deg(probe.predict_deg(x_test), az_test)
    assert err.max() < 0.5  # extrapolates to azimuths it never saw
    assert shuffled_control(x_fit, az_fit, x_test, az_test, 1e-6, rng) > 45.0


def test_probe_on_shuffled_labels_is_near_chance():
    rng = np.random.default_rng(1)
    x_fit, az_fit = synthetic_states(TRAIN_AZIMUTHS, 40, rng, noise=0.3)
    x_test, az_test = synthetic_states(HELDOUT_AZIMUTHS, 40, rng, noise=0.3)
    errors = [shuffled_control(x_fit, az_fit, x_test, az_test, 1.0, rng) for _ in range(5)]
    assert abs(np.mean(errors) - CHANCE_ERROR_DEG) < 25.0
    # And features unrelated to the angle give chance with true labels too.
    probe = fit_angle_probe(rng.normal(size=x_fit.shape), az_fit, ridge=1.0)
    err = angular_error_deg(probe.predict_deg(rng.normal(size=x_test.shape)), az_test).mean()
    assert err > 45.0


def test_angular_error_wraps_around_the_circle():
    np.testing.assert_allclose(angular_error_deg([359.0, 10.0, 180.0], [1.0, 350.0, 0.0]),
                               [2.0, 20.0, 180.0])  # fmt: skip


def test_silhouette_separates_clusters_and_not_noise():
    rng = np.random.default_rng(2)
    labels = np.repeat([45.0, 135.0, 225.0], 30)
    centres = {45.0: [5, 0], 135.0: [0, 5], 225.0: [-5, -5]}
    tight = np.array([centres[a] for a in labels]) + 0.1 * rng.normal(size=(90, 2))
    s = silhouette_per_view(tight, labels)
    assert set(s) == {45.0, 135.0, 225.0} and min(s.values()) > 0.9
    noise = silhouette_per_view(rng.normal(size=(90, 2)), labels)
    assert max(abs(v) for v in noise.values()) < 0.2
    with pytest.raises(ValueError, match="2 viewpoints"):
        silhouette_per_view(tight[:30], labels[:30])
