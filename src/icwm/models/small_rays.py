"""Where the small backbone's per-keypoint rays come from (``SmallICWM``'s ray inputs).

The observation MLP reads one ray [6] per image keypoint, or none. exp_ray reads the true
camera's ray map; a ``ray_estimate`` model reads its ``RayEstimator``'s estimate (with the
camera its clips' geometry read in place of the estimate's where the batch carries
``clips_camera``: ``ray_source="clips_geometry"``), or the true rays under the
``ray_source="truth"`` diagnostic. In training the estimate is fit to the true rays
(``ray_loss``) and the policy may read a teacher input instead (``ray_policy_input``).
With ``action_frame="camera_yaw"`` the rays the policy reads are turned into the yaw frame
of the camera they describe, whose azimuth (``frame_azimuth`` [B]) turns the decoded
actions back to the world (``icwm.policy.icwm_policy.ModelPolicy``).
A mixin so that these stay methods of the model (tests and the policy call them there)
while the model file keeps to the sequence.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from icwm.models.base import as_tensor
from icwm.models.cache import ContextCache
from icwm.models.ray_estimate import noisy_camera, orbit_rays, rays_about_z


class RayInputs:
    """Needs ``cfg``, ``variant``, ``device``, ``obs_encoder`` and ``ray_estimator`` (None
    without an estimate), as ``SmallICWM`` has them."""

    def _point_rays(self, features, batch, context, extras) -> torch.Tensor | None:
        """The per-keypoint rays [B, K, 6] the observation MLP reads (None: it reads none):
        exp_ray's true map; ray_source="truth"'s; the estimate, with clips_geometry's
        camera where the batch has one; in training, the teacher input and ``ray_loss``.
        In the camera's yaw frame under ``action_frame="camera_yaw"``, its azimuth [B]
        then in ``extras["frame_azimuth"]`` (when extras is given)."""
        point_rays, azimuth = self._world_point_rays(features, batch, context, extras)
        if point_rays is None or self.cfg.small.action_frame == "world":
            return point_rays
        if azimuth is None:
            raise ValueError(
                "action_frame='camera_yaw' needs the azimuth of the camera the rays describe: "
                "batch['camera_params'] [B, 4] for exp_ray, 'true_camera_params' for "
                "ray_source='truth' (ModelPolicy.set_system adds both)"
            )
        azimuth = azimuth.to(point_rays.dtype)
        if extras is not None:
            extras["frame_azimuth"] = azimuth
        return rays_about_z(point_rays, -azimuth)

    def _world_point_rays(self, features, batch, context, extras):
        """(``_point_rays``'s rays [B, K, 6] in the world frame, or None; the azimuth [B] of
        the camera they describe, or None where it is not known)."""
        cfg, device = self.cfg, self.device
        ray_map = batch.get("ray_map")
        if self.variant == "exp_ray":  # the camera, as a ray map only (no camera words)
            if ray_map is None:
                raise ValueError(
                    "an exp_ray model needs batch['ray_map'] [B, 6, H, W]: the Plücker ray "
                    "map of each query's camera (icwm.envs.raymap.ray_map)"
                )
            rays = self.obs_encoder.rays_at_points(features, as_tensor(ray_map, device))
            return rays, _azimuth(batch, "camera_params", device)
        if self.ray_estimator is not None and batch.get("true_ray_map") is not None:
            # ModelPolicy(ray_source="truth"): the true rays in the estimate's place, the
            # success a perfect estimate would buy (a diagnostic; it reveals psi)
            true_map = as_tensor(batch["true_ray_map"], device)
            rays = self.obs_encoder.rays_at_points(features, true_map)
            return rays, _azimuth(batch, "true_camera_params", device)
        if self.ray_estimator is None:
            return None, None
        given = batch.get("clips_camera")  # [B, 4] (NaN: the estimate's), clips_geometry's
        given = None if given is None else as_tensor(given, device)
        rays, azimuth = self.estimated_view(features.float(), context, given)
        if extras is not None and ray_map is not None:  # training: the true map, a target
            true = self.obs_encoder.rays_at_points(features, as_tensor(ray_map, device))
            true = true.to(rays.dtype)
            extras["ray_loss"] = F.mse_loss(rays, true)
            teacher = cfg.small.ray_policy_input
            if teacher != "estimate":  # teacher input; the estimate (trained by ray_loss
                # alone) takes its place at evaluation
                azimuth = _azimuth(batch, "camera_params", device)
                if teacher == "noisy_camera":  # a moved camera's rays: an estimate's error
                    true, azimuth = self.moved_camera(features, batch)
                    true = true.to(rays.dtype)
                rays = true + cfg.small.ray_truth_noise * torch.randn_like(true)
        return rays, azimuth

    def moved_camera_rays(self, features: torch.Tensor, batch: dict) -> torch.Tensor:
        """Rays [B, K, 6] at the query's keypoints of its true camera (``camera_params``
        [B, 4] from ``RayMapCollate``) moved by Gaussian noise of std ``ray_camera_noise``."""
        return self.moved_camera(features, batch)[0]

    def moved_camera(self, features: torch.Tensor, batch: dict):
        """(``moved_camera_rays``'s rays [B, K, 6], the moved camera's azimuth [B])."""
        camera = noisy_camera(batch.get("camera_params"), self.cfg.small.ray_camera_noise,
                              features.device)  # fmt: skip
        points = self.ray_estimator.points(features)
        rays = orbit_rays(camera, points, self.cfg.image_size, self.cfg.obs_mode == "rgb")
        return rays, camera["azimuth"]

    def estimate_rays(
        self,
        features: torch.Tensor,
        context: ContextCache | None,
        clips_camera: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Query features [B, F] -> estimated rays [B, K, 6], from the clips where the
        model has them (``ray_estimate``); ``clips_camera`` [B, 4] replaces parts of a
        "camera" estimate (``RayEstimator.forward``)."""
        return self.estimated_view(features, context, clips_camera)[0]

    def estimated_view(
        self,
        features: torch.Tensor,
        context: ContextCache | None,
        clips_camera: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(``estimate_rays``'s rays [B, K, 6]; a "camera" estimate's azimuth [B], else
        None)."""
        est = self.ray_estimator
        clips = () if context is None or context.clip_motion is None else (
            context.clip_motion, context.clip_moves, context.clip_valid
        )  # fmt: skip
        if est.form != "camera":
            return est(features, *clips, clips_camera=clips_camera), None
        camera = est.camera(features, *clips, clips_camera=clips_camera)
        rays = orbit_rays(camera, est.points(features), est.image_size, est.align_corners)
        return rays, camera["azimuth"]


def _azimuth(batch: dict, key: str, device: torch.device) -> torch.Tensor | None:
    """Column 0 (azimuth, radians) of ``batch[key]`` [B, 4], or None without it."""
    params = batch.get(key)
    return None if params is None else as_tensor(params, device).float()[:, 0]
