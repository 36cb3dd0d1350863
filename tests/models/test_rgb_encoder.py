"""The image encoder must see the image at initialisation: with PyTorch's default conv
init every spatial-softmax keypoint sat at the image centre for every frame (spread across
images 1.7e-5) and stayed there through training, so RGB policies were blind."""

import numpy as np
import torch

from icwm.envs.psi import SystemConfig
from icwm.envs.tabletop import TabletopConfig, TabletopEnv
from icwm.models.config import ModelConfig
from icwm.models.encoders import RGBEncoder


def _tabletop_frames(n_layouts: int = 4, size: int = 64) -> torch.Tensor:
    """[M, 3, H, W] uint8: a few layouts, each from two azimuths."""
    env = TabletopEnv(TabletopConfig(task="reach_red_block", image_size=size))
    frames = []
    for seed in range(n_layouts):
        env.reset(seed=seed)
        views = env.render_views([SystemConfig().with_azimuth(a) for a in (30.0, 240.0)])
        frames.extend(views)
    env.close()
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()


def test_spatial_keypoints_differ_across_real_frames_at_init():
    torch.manual_seed(0)
    cfg = ModelConfig(variant="exp", obs_mode="rgb", image_size=64)
    encoder = RGBEncoder(cfg)
    images = _tabletop_frames()
    with torch.no_grad():
        keypoints = encoder(images).view(len(images), -1, 2)  # [M, K, 2]
        x = images.float() / 255.0 - 0.5
        logits = encoder.stem(x) * encoder.log_temperature.exp()
        attention = logits.flatten(2).softmax(-1)  # [M, K, H*W]
    spread = keypoints.std(dim=0).mean().item()
    assert spread > 1e-2, f"keypoints barely move between images (spread {spread:.2e})"
    # Attention is far from uniform (1 / (H*W) = ~0.001 at 32x32 maps).
    assert attention.max(dim=-1).values.mean().item() > 10.0 / attention.shape[-1]
