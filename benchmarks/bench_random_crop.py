"""What random-crop augmentation costs a training step with the frozen image encoder.

The cpu preset freezes its pretrained encoder and computes every frame's features once, so
a step runs the transformer only. A random crop changes the pixels every step, so the
frozen conv stem must run (forward only) on every image of every step. This times one
optimiser step of the cpu preset's model (RGB 64 px, d_model 64, 2 layers, batch 128) for
EXP and EXP-ray, with precomputed features (the baseline) and with crop + on-the-fly
encoding, and prints the ratio. Images are random (the cost does not depend on them).

    python benchmarks/bench_random_crop.py [--steps 10] [--batch 128] [--pad 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from icwm.envs.psi import CameraConfig
from icwm.envs.raymap import ray_map
from icwm.models import build_model
from icwm.models.uniform import UniformTokenizer
from icwm.pipeline.config import PipelineConfig
from icwm.train.augment import random_shift, step_generator


def step_time(variant: str, crop: bool, steps: int, batch: int, pad: int) -> float:
    """Median seconds of one step (forward, backward, optimiser) over ``steps``."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(PipelineConfig().model_for(variant), chunk=1, max_action_tokens=8)
    model = build_model(cfg, UniformTokenizer(chunk=1)).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    rng = np.random.default_rng(0)
    size = cfg.image_size
    images = torch.from_numpy(rng.integers(0, 256, (batch, 3, size, size), dtype=np.uint8))
    cams = [CameraConfig(azimuth_deg=float(a)) for a in rng.choice([30, 60, 90, 120], batch)]
    base = {
        "instruction": ["reach the red block"] * batch,
        "camera": torch.tensor([[c.azimuth_deg, c.elevation_deg] for c in cams]),
        "ray_map": torch.from_numpy(np.stack([ray_map(c, size) for c in cams])),
        "actions": torch.from_numpy(rng.uniform(-1, 1, (batch, 1, 7)).astype(np.float32)),
    }
    with torch.no_grad():
        features = model.obs_encoder.backbone(images)  # what encode_frames stores
    times = []
    for step in range(steps + 2):  # two warm-up steps
        t0 = time.perf_counter()
        if crop:
            b = random_shift({**base, "query_obs": images}, pad, step_generator(0, step))
        else:
            b = {**base, "query_obs": features}
        loss = model.loss(b)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[2:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--pad", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"load average {os.getloadavg()[0]:.1f}, {args.threads} torch thread(s)")
    for variant in ("exp", "exp_ray"):
        base = step_time(variant, False, args.steps, args.batch, args.pad)
        crop = step_time(variant, True, args.steps, args.batch, args.pad)
        print(
            f"{variant:8s} precomputed features {1e3 * base:7.1f} ms/step | random crop "
            f"(pad {args.pad}) + frozen encoder on the fly {1e3 * crop:7.1f} ms/step | "
            f"ratio {crop / base:.2f}x"
        )


if __name__ == "__main__":
    main()
