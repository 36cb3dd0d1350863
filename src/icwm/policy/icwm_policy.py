"""ModelPolicy: an ActionModel + its action tokenizer as a closed-loop Policy.

Deployment as in the paper: ``probe(env)`` records a pool of M (=20) interaction clips
under the current configuration; ``set_context(pool)`` installs it; every
``predict_action`` then draws N clips from the pool (per step = the paper, or once per
episode), runs the model and decodes the FAST chunk [T, 7]. The caller executes the
chunk and asks again (replanning after each chunk).

Caching: the whole pool is encoded once in ``set_context`` (clip tokens and, with the
small backbone's per-clip attention, each clip's key/values); a step's N clips are then
gathered from that cache, so resampling every step costs no re-encoding.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch

from icwm.envs.probe_targets import ProbeStrategy
from icwm.envs.psi import SystemConfig
from icwm.errors import UserError
from icwm.geometry import actions_about_z
from icwm.models.ablations import apply_context_ablation
from icwm.models.base import ActionModel
from icwm.models.clip_geometry import TcpDetector
from icwm.policy.base import (
    ABLATION_MODES,
    CONTEXT_SAMPLINGS,
    GEOMETRY_CLIPS,
    GEOMETRY_READS,
    RAY_SOURCES,
    AblationMode,
    ContextSampling,
    GeometryClips,
    GeometryReads,
    Policy,
    RaySource,
)
from icwm.policy.clips_camera import ClipsCamera
from icwm.tokenizers.protocol import ActionTokenizer
from icwm.types import ABLATIONS, ACTION_DIM, Ablation, ClipPool

POLICY_ABLATIONS = ABLATIONS  # (icwm.types: the one list)


def obs_key(obs_mode: str) -> str:
    return {"rgb": "image", "keypoints": "keypoints"}[obs_mode]


def to_model_obs(x: np.ndarray, obs_mode: str) -> torch.Tensor:
    """Env layout -> model layout: rgb [..., H, W, 3] uint8 -> [..., 3, H, W];
    keypoints [..., K, 2] -> float32."""
    x = np.asarray(x)
    if obs_mode == "rgb":
        if x.shape[-1] != 3:
            raise ValueError(f"rgb observations must be [..., H, W, 3], got {x.shape}")
        return torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, -3)).astype(np.uint8))
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


class ModelPolicy(Policy):
    """``icwm.policy.base.Policy`` over an ActionModel (every hook but ``bind``).

    model: an ActionModel (variant mv | exp | icwm); model.cfg is its ModelConfig.
    tokenizer: the action tokenizer the model was trained with (``icwm.tokenizers``'
      ActionTokenizer); ``decode(ids, strict=False)`` pads/truncates a wrong-length decode
      and counts it in its ``decode_failures``, which this policy mirrors.
    n_context: clips per step (None: what the model was trained with).
    ablation: context ablation at test time. ``false_context`` is data-side: give
      ``set_context`` a pool recorded under psi rotated 180 degrees (the harness does).
    ablation_mode: no_actions / no_images left out of the sequence ("omit", the paper's
      for Qwen) or zeroed ("zero"); "auto": omit where the model can (AblationMode).
    ray_source: "truth" gives a ``ray_estimate`` model the true camera's rays in place of
      its estimate (``set_system`` supplies them): the identification upper bound, a
      diagnostic that reveals psi, never a policy to report as ICWM or MV.
    ray_truth_azimuth_error_deg: with ray_source "truth", the rays of the true camera
      turned by this azimuth: what an identification error of that size costs.
    tcp_detector: with ray_source "clips_geometry" (icwm, a "camera" estimate), the
      ``TcpDetector`` that finds the TCP in the clips' frames; every step the clips' TCP
      motion gives the camera (``icwm.models.clip_geometry``) whose parts
      ``geometry_reads`` names replace the estimate's. It reads the clips only, never psi.
    geometry_reads: "azimuth", "view" (and elevation) or "camera" (and distance).
    geometry_clips: read the step's drawn clips ("drawn") or the whole pool ("pool").
    geometry_outliers: > 0 reads the clips again without those whose motion misses the
      first reading's by more than this many times the median clip's (0: one reading;
      ``orbit_view_from_clips``' outlier_factor).
    """

    def __init__(
        self,
        model: ActionModel,
        tokenizer: ActionTokenizer,
        n_context: int | None = None,
        context_sampling: ContextSampling = "per_step",
        ablation: Ablation = "none",
        use_cache: bool = True,
        seed: int = 0,
        ablation_mode: AblationMode = "auto",
        ray_source: RaySource = "estimate",
        ray_truth_azimuth_error_deg: float = 0.0,
        tcp_detector: TcpDetector | None = None,
        geometry_reads: GeometryReads = "azimuth",
        geometry_clips: GeometryClips = "drawn",
        geometry_outliers: float = 0.0,
    ) -> None:
        if ablation not in POLICY_ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r}; valid: {', '.join(POLICY_ABLATIONS)}")
        if ablation_mode not in ABLATION_MODES:
            raise ValueError(
                f"unknown ablation_mode {ablation_mode!r}; valid: {', '.join(ABLATION_MODES)}"
            )
        if context_sampling not in CONTEXT_SAMPLINGS:
            raise ValueError(
                f"unknown context_sampling {context_sampling!r}; "
                f"valid: {', '.join(CONTEXT_SAMPLINGS)}"
            )
        self.model, self.tokenizer, self.cfg = model, tokenizer, model.cfg
        self.variant = model.variant
        if ray_source not in RAY_SOURCES:
            raise ValueError(f"unknown ray_source {ray_source!r}; valid: {', '.join(RAY_SOURCES)}")
        if ray_source == "truth" and not self.cfg.estimates_rays:
            raise UserError(
                "ray_source='truth' replaces a ray estimate; this checkpoint has none (train "
                "with --train.model.small.ray-estimate; exp_ray reads the true rays anyway)"
            )
        if ray_truth_azimuth_error_deg and ray_source != "truth":
            raise ValueError("ray_truth_azimuth_error_deg needs ray_source='truth'")
        if ray_source == "clips_geometry":
            if self.variant != "icwm" or self.cfg.small.ray_estimate_form != "camera":
                raise UserError(
                    "ray_source='clips_geometry' reads the clips into a camera estimate: it "
                    "needs an icwm checkpoint trained with --train.model.small.ray-estimate "
                    f"and ray-estimate-form camera (this one: {self.variant}, form "
                    f"{self.cfg.small.ray_estimate_form!r}, ray_estimate "
                    f"{self.cfg.small.ray_estimate})"
                )
            if tcp_detector is None:
                raise UserError(
                    "ray_source='clips_geometry' needs a TCP detector (--tcp-detector DIR, "
                    "trained with `icwm train tcp-detector`)"
                )
        if tcp_detector is not None and ray_source != "clips_geometry":
            raise ValueError("a tcp_detector is read only with ray_source='clips_geometry'")
        if geometry_reads not in GEOMETRY_READS:
            raise ValueError(
                f"unknown geometry_reads {geometry_reads!r}; valid: {', '.join(GEOMETRY_READS)}"
            )
        if geometry_clips not in GEOMETRY_CLIPS:
            raise ValueError(
                f"unknown geometry_clips {geometry_clips!r}; valid: {', '.join(GEOMETRY_CLIPS)}"
            )
        if geometry_outliers < 0 or (geometry_outliers and ray_source != "clips_geometry"):
            raise ValueError(
                f"geometry_outliers {geometry_outliers:g}: a factor >= 0 for "
                "ray_source='clips_geometry' (0: read the clips once)"
            )
        self.geometry_reads, self.geometry_clips = geometry_reads, geometry_clips
        self.geometry_outliers = float(geometry_outliers)
        self.clips_camera = (
            None if tcp_detector is None
            else ClipsCamera(tcp_detector, geometry_reads, geometry_clips, geometry_outliers)
        )  # fmt: skip
        self.ray_source: RaySource = ray_source
        self.ray_truth_azimuth_error_deg = float(ray_truth_azimuth_error_deg)
        n = self.cfg.n_context if n_context is None else int(n_context)
        if self.variant == "icwm" and not 0 <= n <= self.cfg.max_context:
            raise ValueError(f"n_context={n} must be in [0, max_context={self.cfg.max_context}]")
        self.n_context = n if self.variant == "icwm" else 0
        self.context_sampling, self.ablation, self.use_cache = context_sampling, ablation, use_cache
        self.ablation_mode = self._resolve_mode(ablation, ablation_mode)
        # What the model leaves out of its sequence itself (the rest is zeroed here).
        omit = self.ablation_mode == "omit" and ablation in ("no_actions", "no_images")
        self._model_ablation = ablation if omit else "none"
        self.rng = np.random.default_rng(seed)
        self.decode_failures = 0  # chunks whose ids decoded to the wrong length
        self.camera: tuple[float, float] | None = None  # EXP's oracle input
        # EXP-ray's input, or ray_source="truth"'s: [6, S, S] of the true camera
        self.ray_map: torch.Tensor | None = None
        self.camera_params: torch.Tensor | None = None  # [4]: that camera's parameters
        self.pool: ClipPool | None = None
        self._pool_batch: dict[str, torch.Tensor] | None = None
        self._pool_cache = None
        self._held: np.ndarray | None = None

    def _resolve_mode(self, ablation: str, mode: str) -> str:
        omissible = ablation in self.model.omitted_ablations
        if mode == "auto":
            return "omit" if omissible else "zero"
        if mode == "omit" and ablation in ("no_actions", "no_images") and not omissible:
            raise ValueError(
                f"{type(self.model).__name__} cannot leave {ablation!r} out of its sequence "
                f"(it omits only {list(self.model.omitted_ablations)}); use ablation_mode "
                "'zero' or 'auto'"
            )
        return mode

    # ---- what the harness / server calls -----------------------------------------------
    @property
    def uses_context(self) -> bool:
        """Whether the policy wants a probe pool (the harness probes only then)."""
        return self.variant == "icwm"

    def reseed(self, rng: np.random.Generator) -> None:
        self.rng = np.random.default_rng(rng.integers(2**63))

    def set_system(self, psi: SystemConfig) -> None:
        """The true configuration: only the oracles read it, EXP its camera angle and
        EXP-ray its camera's whole geometry (azimuth, elevation, distance, fov, look-at)
        as the ray map of the model's image size (and ray_source="truth" that map)."""
        self.camera = (float(psi.camera.azimuth_deg), float(psi.camera.elevation_deg))
        if self.variant == "exp_ray" or self.ray_source == "truth":
            from icwm.envs.raymap import ray_map

            if self.ray_source == "truth" and self.ray_truth_azimuth_error_deg:
                psi = psi.rotated(self.ray_truth_azimuth_error_deg)  # a camera this far off
            self.ray_map = torch.from_numpy(ray_map(psi.camera, self.cfg.image_size).copy())
            # its azimuth, elevation, distance and fovy (RayMapCollate's camera_params):
            # the frame a camera_yaw model turns its actions by
            cam = psi.camera
            self.camera_params = torch.tensor(
                [math.radians(cam.azimuth_deg), math.radians(cam.elevation_deg),
                 cam.distance, math.radians(cam.fovy_deg)], dtype=torch.float32,
            )  # fmt: skip

    def reset(self) -> None:
        self._held = None  # per_episode: a fresh draw of N clips for the next episode

    def fork(self) -> ModelPolicy:
        """A copy for another session: shared weights, own pool, cache and counters."""
        other = copy.copy(self)
        other.pool, other._pool_batch, other._pool_cache, other._held = None, None, None, None
        if self.clips_camera is not None:  # its own pool's readings
            other.clips_camera = copy.copy(self.clips_camera)
            other.clips_camera.set_pool(None)
        other.rng = np.random.default_rng(self.rng.integers(2**63))
        other.decode_failures = 0
        return other

    def probe(
        self, env, n_probes: int = 20, strategy: ProbeStrategy = "random",
        rng: np.random.Generator | None = None, restore: bool = True,
    ) -> ClipPool:  # fmt: skip
        """Record the probe pool under env's current psi (``icwm.envs.probing``): targets
        in the workspace box, clear of the objects; the env is back at its start after
        (restore=True: the exact simulator state; False: driven back, as on hardware)."""
        from icwm.envs.probing import run_probe

        clips = run_probe(
            env, n_probes=n_probes, strategy=strategy, rng=rng if rng is not None else self.rng,
            clip_steps=self.cfg.clip_steps, restore=restore,
        )  # fmt: skip
        key = obs_key(self.cfg.obs_mode)
        return ClipPool(
            start_obs=np.stack([s[key] for s, _, _ in clips]),
            actions=np.stack([a for _, a, _ in clips]).astype(np.float32),
            end_obs=np.stack([e[key] for _, _, e in clips]),
            psi=env.psi.to_dict(),
        )

    def set_context(self, pool: ClipPool | None) -> None:
        """Install the probe pool (None: no context). Encodes the whole pool once."""
        self.pool, self._pool_batch, self._pool_cache, self._held = pool, None, None, None
        if self.clips_camera is not None:
            self.clips_camera.set_pool(None)
        if pool is None or not self.uses_context:
            return
        if len(pool) == 0:
            raise ValueError("the probe pool is empty: probe with n_probes >= 1")
        if pool.actions.shape[1] != self.cfg.clip_steps:
            raise ValueError(
                f"probe clips have {pool.actions.shape[1]} actions each, the model was trained "
                f"on clips of clip_steps={self.cfg.clip_steps}"
            )
        batch = {
            "context_start": to_model_obs(pool.start_obs, self.cfg.obs_mode)[None],
            "context_actions": torch.from_numpy(pool.actions.astype(np.float32))[None],
            "context_end": to_model_obs(pool.end_obs, self.cfg.obs_mode)[None],
            "context_mask": torch.ones(1, len(pool), dtype=torch.bool),
        }
        if self.ablation in ("no_actions", "no_images") and self.ablation_mode == "zero":
            # Ablating the pool = ablating every sample drawn from it (element-wise zeros).
            batch = apply_context_ablation(batch, self.ablation)
        self._pool_batch = batch
        if self.clips_camera is not None and self.ablation != "no_images":
            self.clips_camera.set_pool(batch)
        if self.use_cache:
            # The pool's cache, or None when the model cannot cache it (every step then
            # encodes its own N clips). Built under this policy's ablation.
            self.model.set_ablation(self._model_ablation)
            self._pool_cache = self.model.encode_pool(batch)

    def predict_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """obs (env layout) -> actions [T, 7] in [-1, 1]."""
        batch, cache = self.step_inputs(obs, instruction)
        self.model.set_ablation(self._model_ablation)  # the model may be shared (serving)
        extras: dict[str, torch.Tensor] = {}
        ids = self.model.generate(batch, context_cache=cache, extras=extras)[0]
        return self._decode(ids, frame_azimuth(extras, 0))

    def step_inputs(self, obs: dict[str, np.ndarray], instruction: str):
        """(the model's batch-1 row, its context cache or None) for one step: the query
        (``query_batch``), this step's clips drawn with this policy's RNG, and with
        ray_source "clips_geometry" the camera they give. The server batches these rows."""
        batch = self.query_batch(obs, instruction)
        cache, index = self._drawn_context(batch)
        if self.ray_source == "clips_geometry":
            batch["clips_camera"] = self._clips_camera(index)
        return batch, cache

    def query_batch(self, obs: dict[str, np.ndarray], instruction: str) -> dict[str, Any]:
        """The model's batch-1 query row, without the context (``predict_action`` and the
        server's batching add it): query_obs [1, ...obs], instruction, and camera [1, 2] /
        ray_map [1, 6, S, S] / proprio [1, P] where the model reads them. ValueError when
        ``obs`` or the oracle input is missing."""
        key = obs_key(self.cfg.obs_mode)
        if key not in obs:
            raise ValueError(
                f"this {self.cfg.obs_mode} policy needs obs[{key!r}]; got keys {sorted(obs)}"
            )
        batch: dict[str, Any] = {
            "query_obs": to_model_obs(obs[key], self.cfg.obs_mode)[None],
            "instruction": [instruction],
        }
        if self.variant == "exp":
            if self.camera is None:
                raise ValueError("the EXP policy needs the camera angle: call set_system(psi)")
            batch["camera"] = torch.tensor([self.camera], dtype=torch.float32)
        if self.variant == "exp_ray":
            if self.ray_map is None:
                raise ValueError("the EXP-ray policy needs the true camera: call set_system(psi)")
            batch["ray_map"] = self.ray_map[None]
            batch["camera_params"] = self.camera_params[None]
        if self.ray_source == "truth":
            if self.ray_map is None:
                raise ValueError("ray_source='truth' needs the true camera: call set_system(psi)")
            batch["true_ray_map"] = self.ray_map[None]
            batch["true_camera_params"] = self.camera_params[None]
        if self.cfg.use_proprio:
            batch["proprio"] = torch.as_tensor(obs["proprio"], dtype=torch.float32)[None]
        return batch

    def metadata(self) -> dict[str, Any]:
        cfg = self.cfg
        shape = (
            [cfg.image_size, cfg.image_size, 3] if cfg.obs_mode == "rgb" else [cfg.n_keypoints, 2]
        )
        return {
            "variant": self.variant, "backbone": cfg.backbone, "obs_mode": cfg.obs_mode,
            "obs_shape": shape, "image_size": cfg.image_size, "num_keypoints": cfg.n_keypoints,
            "chunk_size": cfg.chunk, "context_size": self.n_context, "n_context": self.n_context,
            "clip_steps": cfg.clip_steps, "context_sampling": self.context_sampling,
            "ablation": self.ablation, "ablation_mode": self.ablation_mode,
            "use_proprio": cfg.use_proprio, "ray_source": self.ray_source,
            "ray_truth_azimuth_error_deg": self.ray_truth_azimuth_error_deg,
            "geometry_reads": self.geometry_reads, "geometry_clips": self.geometry_clips,
            "geometry_outliers": self.geometry_outliers,
        }  # fmt: skip

    # ---- internals ------------------------------------------------------------------------
    def _draw(self) -> np.ndarray:
        m = len(self.pool)
        return self.rng.choice(m, size=self.n_context, replace=m < self.n_context)

    def _context(self, batch: dict[str, Any]):
        """Adds the step's clips to ``batch`` or returns their cache (None for mv / exp)."""
        return self._drawn_context(batch)[0]

    def _drawn_context(self, batch: dict[str, Any]):
        """``_context``'s (cache or None, the drawn clips' pool indices [N] or None)."""
        if not self.uses_context:
            return None, None
        if self.ablation == "no_context" or self.n_context == 0:
            empty = self._empty_context()
            batch.update(empty)
            return None, None
        if self.pool is None:
            raise RuntimeError(
                "this icwm policy has no probe pool: call set_context(policy.probe(env)) first"
            )
        if self.context_sampling == "per_episode":
            if self._held is None:
                self._held = self._draw()
            index = self._held
        else:
            index = self._draw()
        index_t = torch.as_tensor(index, dtype=torch.long)
        if self._pool_cache is not None:
            return self._pool_cache.select(index_t), index_t
        batch.update({k: v[:, index_t] for k, v in self._pool_batch.items()})
        return None, index_t

    def _clips_camera(self, index: torch.Tensor | None) -> torch.Tensor:
        """[1, 4]: the clips' camera (``ClipsCamera.row``) for the drawn clips ``index``
        [N]; NaN without clips, their images or their commands (no_context, no_images,
        no_actions)."""
        if self.clips_camera is None or self.ablation == "no_actions":
            return torch.full((1, 4), math.nan)
        return self.clips_camera.row(index)

    def _empty_context(self) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        obs = (
            (0, 3, cfg.image_size, cfg.image_size)
            if cfg.obs_mode == "rgb"
            else (0, cfg.n_keypoints, 2)
        )
        dtype = torch.uint8 if cfg.obs_mode == "rgb" else torch.float32
        return {
            "context_start": torch.zeros((1, *obs), dtype=dtype),
            "context_actions": torch.zeros((1, 0, cfg.clip_steps, ACTION_DIM)),
            "context_end": torch.zeros((1, *obs), dtype=dtype),
            "context_mask": torch.zeros((1, 0), dtype=torch.bool),
        }

    def _decode(self, ids: list[int], frame_azimuth: float | None = None) -> np.ndarray:
        """Ids -> the chunk [T, 7] in [-1, 1], in the world frame: a camera_yaw model's
        chunk turned back by its camera's azimuth ``frame_azimuth`` (radians)."""
        before = self.tokenizer.decode_failures
        chunk = self.tokenizer.decode(ids, strict=False)
        self.decode_failures += int(self.tokenizer.decode_failures) - int(before)
        chunk = np.asarray(chunk, dtype=np.float32).reshape(-1, ACTION_DIM)
        if frame_azimuth is not None:
            chunk = actions_about_z(chunk, frame_azimuth)
        return np.clip(chunk, -1.0, 1.0)


def frame_azimuth(extras: dict[str, torch.Tensor], row: int) -> float | None:
    """Row ``row``'s ``frame_azimuth`` (radians) from ``ActionModel.generate``'s extras, or
    None when the model's actions are in the world frame."""
    azimuth = extras.get("frame_azimuth")
    return None if azimuth is None else float(azimuth[row])
