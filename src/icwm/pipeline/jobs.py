"""Each stage's job config, built from the PipelineConfig and the run's ``Layout``: the
nested configs of ``icwm run`` with the fields the pipeline owns filled in
(``owned_fields.SET_BY_PIPELINE``): collect, render and probe per camera setting, the
encoder, the tokenizer, each training run and each evaluation. ``steps.plan`` hashes
them and turns them into stages."""

from __future__ import annotations

import dataclasses

from icwm.pipeline.config import PipelineConfig
from icwm.pipeline.layout import GEO_MODEL, GEO_SUFFIX, Layout, run_name


def setting_keys(cfg: PipelineConfig, k: int) -> set[str]:
    """psi keys of camera setting ``k``'s views (its azimuths, turned by its offset)."""
    from icwm.envs.psi import CameraConfig, SystemConfig, camera_rig

    el, dist, fov = cfg.camera_settings[k]
    base = SystemConfig(camera=CameraConfig(elevation_deg=el, distance=dist, fovy_deg=fov))
    return {p.key for p in camera_rig(cfg.setting_azimuths(k), base)}


def collect_config(cfg: PipelineConfig, lay: Layout):
    """``data.collect`` writing the dataset, for the data's tasks."""
    return dataclasses.replace(cfg.data.collect, out=str(lay.dataset), tasks=cfg.data.tasks)


def _modes(cfg: PipelineConfig) -> str:
    return "both" if cfg.train.encoder_pretrain_steps else cfg.train.model.obs_mode


def render_config(cfg: PipelineConfig, lay: Layout, k: int = 0):
    """``data.render`` at training camera setting ``k`` (every len(settings)-th demo)."""
    settings = cfg.camera_settings
    el, dist, fov = settings[k]
    return dataclasses.replace(
        cfg.data.render, path=str(lay.dataset), azimuths=cfg.setting_azimuth_spec(k),
        elevation_deg=el, distance=dist, fovy_deg=fov, modes=_modes(cfg),
        episode_stride=len(settings), episode_offset=k,
    )  # fmt: skip


def encoder_config(cfg: PipelineConfig, lay: Layout):
    from icwm.train.pretrain import EncoderPretrainConfig

    m, r = cfg.train.model.small, cfg.data.render
    return EncoderPretrainConfig(
        dataset=str(lay.dataset), out=str(lay.encoder), views=cfg.trained_views,
        conv_channels=m.conv_channels, spatial_keypoints=m.spatial_keypoints,
        image_size=r.image_size, steps=cfg.train.encoder_pretrain_steps,
        seed=cfg.train.shared_seed,
    )  # fmt: skip


def probe_config(cfg: PipelineConfig, lay: Layout, k: int = 0):
    """``data.probe``: pools of the training azimuths at camera setting ``k``."""
    el, dist, fov = cfg.camera_settings[k]
    r = cfg.data.render
    return dataclasses.replace(
        cfg.data.probe, path=str(lay.dataset), azimuths=cfg.setting_azimuth_spec(k),
        clip_steps=cfg.train.model.clip_steps, image_size=r.image_size, elevation_deg=el,
        distance=dist, fovy_deg=fov, modes=cfg.train.model.obs_mode, workers=r.workers,
    )  # fmt: skip


def tokenizer_config(cfg: PipelineConfig, lay: Layout):
    """``tokenizer`` on the dataset's demos, in the model's chunks (and in the training
    cameras' yaw frames for a ``camera_yaw`` model)."""
    m = cfg.train.model
    yaw = m.backbone == "small" and m.small.action_frame == "camera_yaw"
    return dataclasses.replace(
        cfg.tokenizer, out=lay.tokenizer, dataset=lay.dataset, chunk=m.chunk,
        yaw_azimuths=cfg.trained_azimuths if yaw else (),
    )  # fmt: skip


def train_config(cfg: PipelineConfig, lay: Layout, variant: str, seed: int | None = None):
    """``train.run`` for one run: its paths, seed, variant and the dataset's views filled in
    (the fields ``SET_BY_PIPELINE`` keeps for the pipeline), the context pool for icwm only."""
    t, run = cfg.train, cfg.train.run
    seed = t.seeds[0] if seed is None else seed
    model = cfg.model_for(variant)
    if t.qwen_tiny:
        model = model.with_qwen(path=str(lay.qwen_tiny))
    data = dataclasses.replace(
        run.data, path=str(lay.dataset), views=cfg.trained_views, obs_mode=model.obs_mode,
        seed=seed,
    )  # fmt: skip
    return dataclasses.replace(
        run, model=model, data=data, tokenizer=str(lay.tokenizer),
        out=str(lay.run_dir(run_name(cfg, variant, seed))), seed=seed,
        context_pool_per_view=run.context_pool_per_view if variant == "icwm" else 0,
        encoder_init=str(lay.encoder) if t.encoder_pretrain_steps else "",
        ckpt_every=min(run.ckpt_every, run.steps), log_every=max(1, min(10, run.steps)),
        resume=True,
    ).aligned()  # fmt: skip


def eval_backend(cfg: PipelineConfig):
    """The backend config of the evaluation stages: LIBERO, or the data's tabletop layout."""
    from icwm.eval.backend_choice import backend_for

    return backend_for(cfg.data.env, cfg.data.collect.layout)


def eval_config(
    cfg: PipelineConfig, lay: Layout, variant: str, ablation: str = "none",
    run: str | None = None, shift: tuple[str, float] | None = None, geometry: bool = False,
    more: bool = False,
):  # fmt: skip
    """Evaluate run ``run`` (default: the variant's only run) as ``variant``: on the eval
    azimuths at the nominal camera, or with one ``shift`` (axis, value) of the camera on
    the shift azimuths (a configuration no training view had). ``geometry``: an icwm run
    read with its clips' geometry (ray_source clips_geometry), as model "icwm_geo".
    ``more``: the held-out azimuths' scenes after the main evaluation's
    (``eval.heldout_episodes``)."""
    from icwm.envs.psi import CameraConfig

    e, r = cfg.eval, cfg.data.render
    run = run or variant
    name = run + GEO_SUFFIX if geometry else run
    # elevation None: the checkpoint's, which is the nominal unless render moved it
    elevation = None if r.elevation_deg == CameraConfig.elevation_deg else r.elevation_deg
    camera = {"elevation_deg": elevation, "distance": r.distance, "fovy_deg": r.fovy_deg}
    first = e.harness.first_episode
    if more:
        azimuths, out = "heldout", lay.more_results(name)
        first, episodes = first + e.harness.episodes, e.heldout_episodes - e.harness.episodes
    elif shift is None:
        azimuths = e.harness.azimuths if ablation == "none" else e.ablation_azimuths
        episodes, out = e.harness.episodes, lay.results(name, ablation)
    else:
        camera[shift[0]] = shift[1]
        azimuths, episodes = e.shift_azimuths, e.shift_episodes
        out = lay.shift_results(name, *shift)
    extra = {}
    if geometry:
        extra = {
            "ray_source": "clips_geometry", "tcp_detector": str(lay.tcp_detector),
            "geometry_reads": e.icwm_geo_reads, "geometry_clips": e.icwm_geo_clips,
            "geometry_outliers": e.icwm_geo_outliers,
        }  # fmt: skip
    return dataclasses.replace(
        e.harness, checkpoint=str(lay.run_dir(run)), suite=cfg.data.tasks, azimuths=azimuths,
        episodes=episodes, first_episode=first, ablation=ablation, **camera,
        label=GEO_MODEL if geometry else variant,
        out=str(out), backend=eval_backend(cfg), **extra,
    )  # fmt: skip
