"""The Qwen ray-map token (icwm.models.qwen.raymap): shapes, the zero start, splicing."""

import numpy as np
import pytest
import torch

from icwm.envs.psi import CameraConfig
from icwm.envs.raymap import ray_map
from icwm.models.qwen.raymap import RayMapToken, splice_ray_tokens


def _maps(size=40):
    cams = [CameraConfig(azimuth_deg=a) for a in (30.0, 135.0)] + [CameraConfig(distance=0.9)]
    return torch.from_numpy(np.stack([ray_map(c, size) for c in cams]))


def test_one_token_per_map_zero_at_start_then_camera_dependent():
    torch.manual_seed(0)
    net = RayMapToken(hidden_size=24)
    maps = _maps()
    out = net(maps)
    assert out.shape == (3, 24)
    assert torch.count_nonzero(out) == 0  # the placeholder's own embedding at first
    out.pow(2).sum().backward()  # zero last layer: a gradient reaches it all the same
    torch.nn.init.normal_(net.out.weight, std=0.1)
    out = net(maps)
    assert not torch.allclose(out[0], out[1]) and not torch.allclose(out[0], out[2])
    assert net(_maps(17)).shape == (3, 24)  # any map size
    with pytest.raises(ValueError, match="ray maps must be"):
        net(maps[:, :3])


def test_splice_adds_tokens_at_the_placeholders_in_order():
    embeds = torch.randn(2, 5, 4, requires_grad=True)
    ids = torch.tensor([[1, 9, 2, 3, 9], [9, 1, 1, 1, 1]])
    rays = torch.arange(12.0).view(3, 4).requires_grad_(True)
    out = splice_ray_tokens(embeds, ids, 9, rays)
    torch.testing.assert_close(out[0, 1], embeds[0, 1] + rays[0])
    torch.testing.assert_close(out[0, 4], embeds[0, 4] + rays[1])
    torch.testing.assert_close(out[1, 0], embeds[1, 0] + rays[2])
    keep = ids != 9
    torch.testing.assert_close(out[keep], embeds[keep])
    out.sum().backward()
    assert rays.grad is not None and embeds.grad is not None
    with pytest.raises(ValueError, match="3 ray placeholder tokens"):
        splice_ray_tokens(embeds, ids, 9, rays[:2])
