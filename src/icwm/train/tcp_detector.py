"""Train the TCP detector that ``ray_source="clips_geometry"`` reads the clips with.

``icwm.models.clip_geometry`` turns the clips' TCP image motion into the camera's azimuth
and elevation; the motion is ~3.3 px per clip on 64 px frames, so the detector has to find
the TCP to a fraction of a pixel on probe frames, where the tool tilts and the arm reaches
further than in the demos. It is trained on the rendered TCP point of every demo frame at
the training views and, where the dataset's probe pools were recorded with keypoints
(``icwm data probe --modes both``), of their start and end frames as well: the camera is
never an input, the rendered point a training target only, as for the encoder.

    icwm train tcp-detector --dataset runs/x/dataset --probe-datasets runs/x/tcp_probes \
        --out runs/x/tcp_detector

Measured 2026-12-24 (the science-geometry preset's stage: 3000 steps on 8448 demo frames
and the run's 40 000 probe clips, 320 s on 2 threads, load 2): 0.28 px held out. On fresh
clips at 135 / 225 degrees, where no training camera was within 8 degrees
(``benchmarks/clips_geometry_error.py``), the point is 0.36 / 0.31 px off and its motion
0.51 / 0.46 px, and 5 clips give the azimuth to 3.9 / 3.7 degrees (the simulator's true
points: 2.5 / 2.4; the learned estimate: 13.4 / 11.9, leaning back into the trained range).

After training it fits the ``DistanceCalibration`` (``calibrate_distance``) on the same
probe pools: the clips' motion scale against each training camera's distance. Read from
a 20-clip pool it names 1.0 and 1.6 m (trained 1.18-1.42) to about 0.05 m, unbiased.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch

from icwm.errors import check_min
from icwm.hashing import hashed_if_set, not_hashed
from icwm.models.clip_geometry import (
    DistanceCalibration,
    TcpDetector,
    fit_distance_calibration,
    orbit_view_from_clips,
)
from icwm.train.threads import torch_threads

TCP = 0  # the TCP is keypoint 0 of every view and pool (icwm.envs.tabletop.keypoint_world)


@dataclasses.dataclass(frozen=True)
class TcpDetectorConfig:
    dataset: str = not_hashed()  # demo views rendered with keypoints (modes "both")
    out: str = not_hashed()  # directory for tcp_detector.safetensors + .json
    # further datasets whose probe pools carry keypoints (the dataset's own are always read)
    probe_datasets: tuple[str, ...] = not_hashed(())
    views: str = "train"  # which stored demo views (DatasetConfig.views)
    conv_channels: tuple[int, ...] = (32, 32, 32)
    spatial_keypoints: int = 16
    hidden: int = 128
    image_size: int = 64
    steps: int = 3000
    batch_size: int = 64
    lr: float = 2e-3
    max_frames: int = 20_000  # demo frames held in RAM (evenly spaced)
    threads: int = not_hashed(0)  # torch threads; 0: torch's default
    seed: int = 0
    # Zoom augmentation: each training frame is magnified about the image centre by a
    # factor drawn log-uniformly from [1, zoom] and its TCP point moved with it (a frame
    # whose point would leave the central 90 % is magnified less). A camera moved along
    # its line of sight to the look-at point changes the image mostly by such a zoom; the
    # perspective and the sharpness of a real closer camera are not simulated. 1: none.
    zoom: float = hashed_if_set(1.0)
    # the distance calibration's reads: clips per read (an eval's probe pool: 20), reads
    # per probe pool
    calibration_clips: int = 20
    calibration_reads: int = 10

    def __post_init__(self):
        check_min("TcpDetectorConfig", "zoom", self.zoom, 1.0)  # 1: no zoom


def _keypoint_pools(path: str):
    """(rgb, keypoints) probe pools of every pool in ``path`` recorded with keypoints."""
    from icwm.data.store import EpisodeStore, read_json

    store = EpisodeStore(path)
    for strategy in store.probe_strategies():
        for key in store.probe_keys(strategy):
            modes = read_json(store.probe_dir(strategy, key) / "meta.json").get("modes", [])
            if "keypoints" in modes and "rgb" in modes:
                yield (
                    store.read_probes(strategy, key, "rgb"),
                    store.read_probes(strategy, key, "keypoints"),
                )


def _probe_frames(path: str) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Start and end frames [M, 3, H, W] with their TCP points [M, 2] of every probe pool
    in ``path`` that was recorded with keypoints."""
    images, points = [], []
    for rgb, kp in _keypoint_pools(path):
        for im, pt in ((rgb.start_obs, kp.start_obs), (rgb.end_obs, kp.end_obs)):
            images.append(_chw(im))
            points.append(torch.from_numpy(np.asarray(pt)[:, TCP].astype(np.float32)))
    return images, points


def _chw(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(images, -1, 1)))


def zoom_frames(
    images: torch.Tensor, points: torch.Tensor, zoom: float, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Magnify each frame about its centre by a factor in [1, zoom] (log-uniform).

    images uint8 [B, 3, H, W], points [B, 2] in [-1, 1] (image edges at +-1, the
    simulator's keypoints) -> float images [B, 3, H, W] (0-255, bilinear) and the points
    [B, 2] scaled by the same factors. A factor is capped so the point stays within
    +-0.9 (never below 1: a point already outside keeps its frame as it is).
    """
    if zoom < 1.0:
        raise ValueError(f"zoom must be >= 1 (1: no zoom), got {zoom}")
    b = len(images)
    scale = torch.exp(torch.rand(b, generator=g) * math.log(zoom))
    room = 0.9 / points.abs().amax(1).clamp_min(1e-6)
    scale = torch.minimum(scale, room).clamp_min(1.0)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0 / scale  # output u samples the input at u / s
    grid = torch.nn.functional.affine_grid(theta, list(images.shape), align_corners=False)
    out = torch.nn.functional.grid_sample(
        images.float(), grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out, points * scale[:, None]


def calibrate_distance(
    detector: TcpDetector, paths: tuple[str, ...], clips: int = 20, reads: int = 10
) -> DistanceCalibration | None:
    """Fit the detector's ``DistanceCalibration`` on the keypoint probe pools in ``paths``
    (the training cameras): the first ``reads`` x ``clips`` clips of each pool cut into
    reads of ``clips`` clips (a smaller pool is one read), each read's motion scale (from
    the detector's points, as at test) against its pool's known camera. None without such
    pools or without motion in them."""
    views, fovy, distance = [], [], []
    for rgb, kp in (pool for path in paths for pool in _keypoint_pools(path)):
        size = min(clips, len(kp.actions))  # clips per read
        m = min(len(kp.actions) // size, reads) if size else 0  # reads of this pool
        if m == 0:
            continue
        n, cam = m * size, kp.psi["camera"]
        start = detector.points(_chw(rgb.start_obs[:n]))
        motion = detector.points(_chw(rgb.end_obs[:n])) - start
        moves = torch.from_numpy(np.asarray(kp.actions[:n], np.float32)[:, :, :3].sum(1))
        fov = torch.full((m,), math.radians(cam["fovy_deg"]))
        views.append(orbit_view_from_clips(
            start.view(m, size, 2), motion.view(m, size, 2), moves.view(m, size, 3),
            torch.ones(m, size, dtype=torch.bool), fov,
        ))  # fmt: skip
        fovy.append(fov)
        distance.append(torch.full((m,), float(cam["distance"])))
    if not views:
        return None
    joined = type(views[0])(*(torch.cat(t) for t in zip(*views, strict=True)))
    try:
        return fit_distance_calibration(joined, torch.cat(fovy), torch.cat(distance))
    except ValueError:  # no read had motion (e.g. pools of zero commands)
        return None


def train_tcp_detector(cfg: TcpDetectorConfig) -> Path:
    """Fit the detector; holds out every 10th demo episode and every 10th probe frame and
    reports their error in pixels. Returns ``out``. Runs on ``cfg.threads`` torch threads
    and gives the caller its own thread count back (the pipeline runs other stages after
    it in the same process)."""
    with torch_threads(cfg.threads):
        return _fit_detector(cfg)


def _fit_detector(cfg: TcpDetectorConfig) -> Path:
    from tqdm.auto import tqdm

    from icwm.train.pretrain import EncoderPretrainConfig, keypoint_frames

    torch.manual_seed(cfg.seed)
    demo = EncoderPretrainConfig(
        dataset=cfg.dataset, out=cfg.out, views=cfg.views, image_size=cfg.image_size,
        max_frames=cfg.max_frames,
    )  # fmt: skip
    x, y, ep = keypoint_frames(demo)
    images, points, held = [x], [y[:, 2 * TCP : 2 * TCP + 2]], [ep % 10 == 0]
    for path in (cfg.dataset, *cfg.probe_datasets):
        more_x, more_y = _probe_frames(path)
        images += more_x
        points += more_y
        held += [torch.arange(len(p)) % 10 == 0 for p in more_y]
    x, y, held = torch.cat(images), torch.cat(points), torch.cat(held)
    n_probe = len(x) - len(ep)
    train, test = torch.nonzero(~held).flatten(), torch.nonzero(held).flatten()
    detector = TcpDetector(cfg.image_size, cfg.conv_channels, cfg.spatial_keypoints, cfg.hidden)
    opt = torch.optim.AdamW(detector.parameters(), cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps)
    g = torch.Generator().manual_seed(cfg.seed)
    bar = tqdm(range(cfg.steps), desc="train tcp detector", unit="step")
    for _ in bar:
        idx = train[torch.randint(len(train), (cfg.batch_size,), generator=g)]
        images, targets = x[idx], y[idx]
        if cfg.zoom > 1.0:
            images, targets = zoom_frames(images, targets, cfg.zoom, g)
        loss = (detector(images) - targets).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(px=f"{loss.item() * cfg.image_size / 2:.2f}")
    detector.eval()
    err = (detector.points(x[test]) - y[test]).abs().mean().item() * cfg.image_size / 2
    print(
        f"tcp detector: held-out error {err:.2f} px over {len(test)} frames "
        f"({len(ep)} demo frames, {n_probe} probe frames in all)"
    )
    detector.distance_calibration = calibrate_distance(
        detector, (cfg.dataset, *cfg.probe_datasets), cfg.calibration_clips, cfg.calibration_reads
    )
    print(
        f"tcp detector: distance calibration {detector.distance_calibration}"
        + ("" if detector.distance_calibration else " (no keypoint probe pools with motion)")
    )
    meta = {
        "config": dataclasses.asdict(cfg),
        "heldout_error_px": err,
        "demo_frames": len(ep),
        "probe_frames": n_probe,
    }
    return detector.save(cfg.out, meta)


def train_detector(cfg: TcpDetectorConfig) -> None:
    """Train the TCP detector on the dataset's rendered TCP points."""
    print(f"tcp detector: {train_tcp_detector(cfg)}")
