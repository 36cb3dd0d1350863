"""Numbers on Psi(T): a linear probe for the camera azimuth and per-viewpoint silhouettes.

The probe regresses (sin az, cos az) from standardised Psi(T) with ridge regression and
reads the angle back with atan2, so it has no wrap-around discontinuity. It is fitted on
the training viewpoints and scored on held-out ones: a low error there means Psi(T) holds
the azimuth as a (linearly readable) continuous quantity, not just a label per seen view.
A probe that outputs a constant or ignores its input has an expected error of about 90
degrees on azimuths spread around the circle (chance).
"""

from __future__ import annotations

import dataclasses

import numpy as np

CHANCE_ERROR_DEG = 90.0  # E|wrap(a - b)| for independent uniform angles


@dataclasses.dataclass(frozen=True)
class AngleProbe:
    mean: np.ndarray  # [d] feature means of the fitting set
    scale: np.ndarray  # [d] feature std (1 where constant)
    weights: np.ndarray  # [d + 1, 2] (bias row last) -> (sin, cos)

    def predict_deg(self, x: np.ndarray) -> np.ndarray:
        """x [n, d] -> azimuth [n] in degrees, [0, 360)."""
        z = (np.asarray(x, np.float64) - self.mean) / self.scale
        sc = np.hstack([z, np.ones((len(z), 1))]) @ self.weights
        return np.degrees(np.arctan2(sc[:, 0], sc[:, 1])) % 360.0


def fit_angle_probe(x: np.ndarray, azimuth_deg: np.ndarray, ridge: float = 1.0) -> AngleProbe:
    """Ridge regression [n, d] -> (sin, cos); ``ridge`` is per sample (scaled by n)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) != len(azimuth_deg) or len(x) < 2:
        raise ValueError(f"need x [n>=2, d] and n azimuths; got {x.shape}, {len(azimuth_deg)}")
    mean, scale = x.mean(0), x.std(0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    z = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])
    a = np.radians(np.asarray(azimuth_deg, np.float64))
    y = np.stack([np.sin(a), np.cos(a)], 1)
    reg = ridge * len(x) * np.eye(z.shape[1])
    reg[-1, -1] = 0.0  # the bias is not shrunk
    weights = np.linalg.solve(z.T @ z + reg, z.T @ y)
    return AngleProbe(mean, scale, weights)


def angular_error_deg(pred_deg: np.ndarray, true_deg: np.ndarray) -> np.ndarray:
    """|pred - true| on the circle, in [0, 180]."""
    d = (np.asarray(pred_deg) - np.asarray(true_deg) + 180.0) % 360.0 - 180.0
    return np.abs(d)


def silhouette_per_view(x: np.ndarray, labels: np.ndarray) -> dict[float, float]:
    """Mean silhouette (Euclidean, on Psi(T) itself, not on a 2-D embedding) per label.

    In [-1, 1]: near 1 = the view's samples sit tightly apart from other views, near 0 =
    overlapping clusters. Needs at least 2 labels."""
    from sklearn.metrics import silhouette_samples

    labels = np.asarray(labels)
    if len(np.unique(labels)) < 2:
        raise ValueError("silhouette needs samples from at least 2 viewpoints")
    s = silhouette_samples(np.asarray(x, np.float64), labels)
    return {float(v): float(s[labels == v].mean()) for v in np.unique(labels)}


def shuffled_control(
    x_fit: np.ndarray, az_fit: np.ndarray, x_test: np.ndarray, az_test: np.ndarray,
    ridge: float, rng: np.random.Generator,
) -> float:  # fmt: skip
    """Mean held-out error of a probe fitted on permuted labels (the chance reference)."""
    probe = fit_angle_probe(x_fit, rng.permutation(az_fit), ridge)
    return float(angular_error_deg(probe.predict_deg(x_test), az_test).mean())
