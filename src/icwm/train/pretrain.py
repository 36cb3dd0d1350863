"""Pretrain the small backbone's RGB encoder to localise what the simulator knows.

The paper's backbone is a pretrained vision-language model: its vision tower already
finds objects. The small CPU backbone starts from nothing, and the action-token NLL alone
is a weak signal for it: trained from scratch on 8 views of ``reach_red_block`` it did not
fit even the training frames in 1000 steps (loss 1.60), while the same encoder regressing
the keypoints directly localised the TCP and the red block to ~0.4 px (64 px images) in
600 steps (measured 2026-12-13). So the encoder can localise; it is given the head start a
pretrained tower has: regress every rendered keypoint (TCP + objects) of the dataset's
views, then the policy is trained with the paper's loss only (``TrainConfig.encoder_init``).

Training, not a model: it reads the episode store (``icwm.data``), which models may not.

    icwm train encoder --dataset runs/quickstart/dataset --out runs/quickstart/encoder
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from icwm.hashing import not_hashed
from icwm.models.config import ModelConfig
from icwm.models.encoders import RGBEncoder
from icwm.models.small_config import SmallBackboneConfig

WEIGHTS, META = "encoder.safetensors", "encoder.json"


@dataclasses.dataclass(frozen=True)
class EncoderPretrainConfig:
    dataset: str = not_hashed()  # an icwm dataset whose views were rendered with modes "both"
    out: str = not_hashed()  # directory for encoder.safetensors + encoder.json
    views: str = "train"  # which stored views (DatasetConfig.views)
    conv_channels: tuple[int, ...] = SmallBackboneConfig.conv_channels
    spatial_keypoints: int = SmallBackboneConfig.spatial_keypoints
    image_size: int = 64
    steps: int = 800
    batch_size: int = 64
    lr: float = 1e-3
    max_frames: int = 20_000  # frames held in RAM (evenly spaced over the dataset)
    seed: int = 0


def keypoint_frames(cfg: EncoderPretrainConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """images uint8 [M, 3, H, W], keypoints [M, K*2], episode index [M]."""
    from icwm.data.dataset import resolve_views, stored_psis
    from icwm.data.store import DatasetError, EpisodeStore

    store = EpisodeStore(cfg.dataset)
    keys = resolve_views(cfg.views, stored_psis(store))
    pairs = [(i, e, k) for i, e in enumerate(store.episode_ids()) for k in keys]
    pairs = [p for p in pairs if store.has_view(p[1], p[2])]
    images, points, episodes = [], [], []
    for i, e, k in pairs:
        modes = store.view_meta(e, k).get("modes", {})
        if "keypoints" not in modes or "rgb" not in modes:
            raise DatasetError(
                f"{cfg.dataset}: view {k} of {e} has {sorted(modes)}; encoder pretraining "
                "needs both (icwm data render --modes both)"
            )
        img = store.view_array(e, k, "rgb")[...]
        kp = store.view_array(e, k, "keypoints")[...]
        images.append(img)
        points.append(kp.reshape(len(kp), -1))
        episodes.append(np.full(len(img), i))
    x, y, ep = np.concatenate(images), np.concatenate(points), np.concatenate(episodes)
    if len(x) > cfg.max_frames:
        keep = np.linspace(0, len(x) - 1, cfg.max_frames).astype(int)
        x, y, ep = x[keep], y[keep], ep[keep]
    if x.shape[1] != cfg.image_size:
        raise DatasetError(f"views are {x.shape[1]} px; image_size is {cfg.image_size}")
    x_t = torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, 1)))
    return x_t, torch.from_numpy(y.astype(np.float32)), torch.from_numpy(ep)


def pretrain_encoder(cfg: EncoderPretrainConfig) -> Path:
    """Fit encoder + a small regression head; returns ``out``. Reports the held-out error
    (every 10th episode) in pixels."""
    from safetensors.torch import save_file
    from tqdm.auto import tqdm

    from icwm.io import write_json_atomic

    torch.manual_seed(cfg.seed)
    x, y, ep = keypoint_frames(cfg)
    held = ep % 10 == 0
    if bool(held.all()):  # under 2 episodes in every 10 (a tiny dataset): hold out the last
        held = ep == ep.max() if ep.max() > ep.min() else torch.zeros_like(held)
    train, test = torch.nonzero(~held).flatten(), torch.nonzero(held).flatten()
    small = SmallBackboneConfig(
        conv_channels=cfg.conv_channels, spatial_keypoints=cfg.spatial_keypoints
    )
    model_cfg = ModelConfig(obs_mode="rgb", image_size=cfg.image_size, small=small)
    encoder = RGBEncoder(model_cfg)
    head = nn.Sequential(nn.Linear(encoder.out_dim, 128), nn.GELU(), nn.Linear(128, y.shape[1]))
    opt = torch.optim.AdamW([*encoder.parameters(), *head.parameters()], cfg.lr)
    g = torch.Generator().manual_seed(cfg.seed)
    bar = tqdm(range(cfg.steps), desc="pretrain encoder", unit="step")
    for _ in bar:
        idx = train[torch.randint(len(train), (cfg.batch_size,), generator=g)]
        loss = (head(encoder(x[idx])) - y[idx]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(l1=f"{loss.item():.4f}")
    with torch.no_grad():
        errs = [(head(encoder(x[s])) - y[s]).abs() for s in test.split(512)]
        err = torch.cat(errs).mean().item() if errs else float("nan")
    px = err * cfg.image_size / 2  # keypoints are in [-1, 1]
    base = (y[test] - y[train].mean(0)).abs().mean().item() * cfg.image_size / 2
    print(f"pretrain encoder: held-out keypoint error {px:.2f} px (mean guess {base:.2f} px)")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (WEIGHTS + ".tmp")
    save_file({k: v.contiguous() for k, v in encoder.state_dict().items()}, str(tmp))
    tmp.replace(out / WEIGHTS)
    meta = {"config": dataclasses.asdict(cfg), "heldout_error_px": px, "mean_guess_px": base}
    write_json_atomic(out / META, meta)
    return out


def load_encoder_init(model: nn.Module, path: str | Path) -> None:
    """Copy a pretrained encoder (``pretrain_encoder``'s output) into ``model``'s RGB
    encoder; the architectures must match (conv channels, spatial keypoints)."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = json.loads((path / META).read_text())["config"]
    cfg = model.cfg
    theirs = (tuple(meta["conv_channels"]), meta["spatial_keypoints"])
    mine = (tuple(cfg.small.conv_channels), cfg.small.spatial_keypoints)
    if cfg.obs_mode != "rgb" or mine != theirs:
        raise ValueError(
            f"encoder {path} was pretrained with (conv_channels, spatial_keypoints) "
            f"{theirs}; the model has obs_mode {cfg.obs_mode!r} and {mine}"
        )
    model.obs_encoder.backbone.load_state_dict(load_file(str(path / WEIGHTS)))


def pretrain(cfg: EncoderPretrainConfig) -> None:
    """Pretrain the RGB encoder on the dataset's rendered keypoints."""
    print(f"encoder: {pretrain_encoder(cfg)}")
