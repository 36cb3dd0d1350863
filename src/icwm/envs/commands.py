"""``icwm env render`` (a labelled PNG grid of one scene from many viewpoints) and
``icwm env info`` (tasks, splits, workspace box)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from icwm.envs.psi import (
    HELDOUT_AZIMUTHS,
    LINK_SCALE_SPLITS,
    SPACERS_M,
    TRAIN_AZIMUTHS,
    CameraConfig,
    Morphology,
    SystemConfig,
    camera_rig,
    check_view_fields,
)
from icwm.errors import check_choice, check_min, check_range
from icwm.io import atomic_path


@dataclasses.dataclass(frozen=True)
class RenderGridConfig:
    task: str = "put_red_block_on_plate"
    azimuths: str = "all"  # split name (train, heldout, all) or a list like "45,135"
    seed: int = 0
    image_size: int = 160
    columns: int = 7
    elevation_deg: float = CameraConfig.elevation_deg
    distance: float = CameraConfig.distance
    link_scale: float = 1.0
    spacer_m: float = 0.0
    distractors: int = 0
    table_texture: str = "default"
    out: Path = Path("docs/tabletop_viewpoints.png")

    def __post_init__(self) -> None:
        from icwm.envs.scene import MAX_DISTRACTORS, TABLE_TEXTURES
        from icwm.envs.tasks import get_task

        get_task(self.task)
        owner = "RenderGridConfig"
        check_view_fields(
            owner, self.azimuths, self.elevation_deg, self.distance, image_size=self.image_size
        )
        check_min(owner, "columns", self.columns, 1)
        check_min(owner, "seed", self.seed, 0)
        Morphology(link_scale=self.link_scale, spacer_m=self.spacer_m)
        check_range(owner, "distractors", self.distractors, 0, MAX_DISTRACTORS)
        check_choice(owner, "table_texture", self.table_texture, TABLE_TEXTURES)


def _label(az: float) -> tuple[str, tuple[int, int, int]]:
    if az in TRAIN_AZIMUTHS:
        return f"az {az:g} train", (40, 160, 60)
    if az in HELDOUT_AZIMUTHS:
        return f"az {az:g} held-out", (200, 40, 40)
    return f"az {az:g}", (90, 90, 90)


def grid_image(images: np.ndarray, labels: list[tuple[str, tuple]], columns: int):
    """[V, H, W, 3] uint8 -> a PIL image: tiles with a coloured border and caption."""
    from PIL import Image, ImageDraw

    v, h, w, _ = images.shape
    pad, cap = 4, 16
    cols = min(columns, v)
    rows = (v + cols - 1) // cols
    canvas = Image.new("RGB", (cols * (w + 2 * pad), rows * (h + 2 * pad + cap)), "white")
    draw = ImageDraw.Draw(canvas)
    for i, (img, (text, color)) in enumerate(zip(images, labels, strict=True)):
        x0 = (i % cols) * (w + 2 * pad)
        y0 = (i // cols) * (h + 2 * pad + cap)
        draw.rectangle([x0, y0, x0 + w + 2 * pad - 1, y0 + h + 2 * pad - 1], fill=color)
        canvas.paste(Image.fromarray(img), (x0 + pad, y0 + pad))
        draw.text((x0 + pad, y0 + h + 2 * pad + 2), text, fill=color)
    return canvas


def render_grid(cfg: RenderGridConfig) -> None:
    """Render one scene (task layout from --seed) from every azimuth of --azimuths and
    write a labelled PNG grid (green: training views, red: held-out views)."""
    from icwm.envs.tabletop import TabletopConfig, TabletopEnv

    morph = Morphology(link_scale=cfg.link_scale, spacer_m=cfg.spacer_m)
    base = SystemConfig(
        camera=CameraConfig(elevation_deg=cfg.elevation_deg, distance=cfg.distance),
        morphology=morph,
    )
    rig = camera_rig(cfg.azimuths, base)
    env = TabletopEnv(
        TabletopConfig(
            task=cfg.task,
            image_size=cfg.image_size,
            psi=base,
            distractors=cfg.distractors,
            table_texture=cfg.table_texture,
        )
    )
    env.reset(seed=cfg.seed)
    images = env.render_views(rig)
    env.close()
    labels = [_label(p.camera.azimuth_deg) for p in rig]
    with atomic_path(cfg.out) as tmp:
        grid_image(images, labels, cfg.columns).save(tmp, format="PNG")
    print(f"wrote {cfg.out} ({len(rig)} views of {cfg.task!r}, seed {cfg.seed})")


@dataclasses.dataclass(frozen=True)
class InfoConfig:
    suite: str = "all"  # reach, push, pick_place, all, or task names
    link_scale: float = 1.0

    def __post_init__(self) -> None:
        from icwm.envs.tasks import resolve_tasks

        resolve_tasks(self.suite)
        Morphology(link_scale=self.link_scale)


def info(cfg: InfoConfig) -> None:
    """Print the tasks (instruction, family, max steps), the psi splits and the
    workspace box of the end-effector."""
    from icwm.envs.tabletop import N_KEYPOINTS, _workspace
    from icwm.envs.tasks import SUITES, TASKS, resolve_tasks

    names = resolve_tasks(cfg.suite)
    width = max(len(n) for n in names)
    print(f"tasks ({len(names)} of suite {cfg.suite!r}):")
    for n in names:
        t = TASKS[n]
        print(f"  {n:<{width}}  {t.family:<10} max {t.max_steps:>3}  {t.instruction!r}")
    print("suites: " + ", ".join(f"{k} ({len(v)})" for k, v in SUITES.items()))
    print(f"azimuths train:    {', '.join(f'{a:g}' for a in TRAIN_AZIMUTHS)}")
    print(f"azimuths held-out: {', '.join(f'{a:g}' for a in HELDOUT_AZIMUTHS)}")
    print(f"link scales: {LINK_SCALE_SPLITS}  spacers (m): {SPACERS_M}")
    from icwm.envs.controller import ControllerConfig

    lo, hi = _workspace(
        Morphology(link_scale=cfg.link_scale).link_scale, ControllerConfig().max_tilt
    )
    print(
        f"workspace box (base frame, link_scale {cfg.link_scale:g}): "
        f"lo {np.round(lo, 3).tolist()} hi {np.round(hi, 3).tolist()}"
    )
    print(f"observation: keypoints [{N_KEYPOINTS}, 2], proprio [8], actions [7]")
