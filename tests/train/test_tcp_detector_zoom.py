"""The TCP detector's zoom augmentation moves each point with its image."""

from __future__ import annotations

import pytest
import torch

from icwm.hashing import hashed_fields
from icwm.train.tcp_detector import TcpDetectorConfig, zoom_frames

SIZE = 64


def _dots(pixels: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """One frame per (column, row) with a single white pixel there, and its point in the
    simulator's normalised coordinates (image edges at +-1)."""
    images = torch.zeros(len(pixels), 3, SIZE, SIZE, dtype=torch.uint8)
    points = torch.zeros(len(pixels), 2)
    for i, (col, row) in enumerate(pixels):
        images[i, :, row, col] = 255
        points[i] = torch.tensor([(col + 0.5) / (SIZE / 2) - 1, (row + 0.5) / (SIZE / 2) - 1])
    return images, points


def _centroid(image: torch.Tensor) -> torch.Tensor:
    """[3, H, W] -> the brightness-weighted centre [2] in normalised coordinates."""
    w = image[0] / image[0].sum()
    rows, cols = torch.meshgrid(torch.arange(SIZE * 1.0), torch.arange(SIZE * 1.0), indexing="ij")
    return torch.stack([(w * cols).sum(), (w * rows).sum()]).add(0.5).div(SIZE / 2).sub(1)


def test_a_zoomed_point_is_where_its_pixel_went():
    images, points = _dots([(40, 20), (10, 50), (32, 32), (5, 30)])
    out, moved = zoom_frames(images, points, 1.5, torch.Generator().manual_seed(0))
    assert out.shape == images.shape and out.dtype == torch.float32
    scale = moved / points
    assert (scale >= 1.0 - 1e-6).all() and (scale <= 1.5 + 1e-6).all()
    assert (scale[:, 0] - scale[:, 1]).abs().max() < 1e-5  # one factor per frame
    assert scale[:3].max() > 1.05  # it does zoom
    for i in range(len(images)):
        assert torch.allclose(_centroid(out[i]), moved[i], atol=0.01), i
    assert moved.abs().max() <= 0.9 + 1e-6 or torch.equal(moved[3], points[3])


def test_a_point_near_the_edge_is_magnified_less_and_never_leaves():
    images, points = _dots([(62, 32), (63, 63)])  # u = 0.953 / both at 0.984
    _, moved = zoom_frames(images, points, 2.0, torch.Generator().manual_seed(1))
    assert torch.equal(moved, points)  # already beyond 0.9: kept as it is


def test_a_zoom_below_1_is_refused_before_it_draws():
    g = torch.Generator().manual_seed(3)
    state = g.get_state()
    with pytest.raises(ValueError, match="zoom must be >= 1"):
        zoom_frames(*_dots([(3, 3)]), 0.8, g)
    assert torch.equal(g.get_state(), state)
    with pytest.raises(ValueError, match="zoom must be >= 1"):
        TcpDetectorConfig(dataset="d", out="o", zoom=0.5)


def test_zoom_enters_the_hash_only_when_set():
    # detectors trained before the field keep their hash
    assert "zoom" not in hashed_fields(TcpDetectorConfig(dataset="d", out="o"))
    assert hashed_fields(TcpDetectorConfig(dataset="d", out="o", zoom=1.25))["zoom"] == 1.25
