"""Where the small backbone's per-keypoint rays come from (``SmallICWM``'s ray inputs).

The observation MLP reads one ray [6] per image keypoint, or none. exp_ray reads the true
camera's ray map; a ``ray_estimate`` model reads its ``RayEstimator``'s estimate (with the
camera its clips' geometry read in place of the estimate's where the batch carries
``clips_camera``: ``ray_source="clips_geometry"``), or the true rays under the
``ray_source="truth"`` diagnostic. In training the estimate is fit to the true rays
(``ray_loss``) and the policy may read a teacher input instead (``ray_policy_input``).
A mixin so that these stay methods of the model (tests and the policy call them there)
while the model file keeps to the sequence.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from icwm.models.base import as_tensor
from icwm.models.cache import ContextCache
from icwm.models.ray_estimate import noisy_camera_rays


class RayInputs:
    """Needs ``cfg``, ``variant``, ``device``, ``obs_encoder`` and ``ray_estimator`` (None
    without an estimate), as ``SmallICWM`` has them."""

    def _point_rays(self, features, batch, context, extras) -> torch.Tensor | None:
        """The per-keypoint rays [B, K, 6] the observation MLP reads (None: it reads none):
        exp_ray's true map; ray_source="truth"'s; the estimate, with clips_geometry's
        camera where the batch has one; in training, the teacher input and ``ray_loss``."""
        cfg, device = self.cfg, self.device
        ray_map = batch.get("ray_map")
        point_rays = None
        if self.variant == "exp_ray":  # the camera, as a ray map only (no camera words)
            if ray_map is None:
                raise ValueError(
                    "an exp_ray model needs batch['ray_map'] [B, 6, H, W]: the Plücker ray "
                    "map of each query's camera (icwm.envs.raymap.ray_map)"
                )
            point_rays = self.obs_encoder.rays_at_points(features, as_tensor(ray_map, device))
        elif self.ray_estimator is not None and batch.get("true_ray_map") is not None:
            # ModelPolicy(ray_source="truth"): the true rays in the estimate's place, the
            # success a perfect estimate would buy (a diagnostic; it reveals psi)
            true_map = as_tensor(batch["true_ray_map"], device)
            point_rays = self.obs_encoder.rays_at_points(features, true_map)
        elif self.ray_estimator is not None:
            given = batch.get("clips_camera")  # [B, 4] (NaN: the estimate's), clips_geometry's
            point_rays = self.estimate_rays(
                features.float(), context, None if given is None else as_tensor(given, device)
            )
            if extras is not None and ray_map is not None:  # training: the true map, a target
                true = self.obs_encoder.rays_at_points(features, as_tensor(ray_map, device))
                true = true.to(point_rays.dtype)
                extras["ray_loss"] = F.mse_loss(point_rays, true)
                teacher = cfg.small.ray_policy_input
                if teacher == "noisy_camera":  # a moved camera's rays: an estimate's error
                    true = self.moved_camera_rays(features, batch).to(point_rays.dtype)
                if teacher != "estimate":  # teacher input; the estimate (trained by
                    # ray_loss alone) takes its place at evaluation
                    noise = cfg.small.ray_truth_noise * torch.randn_like(true)
                    point_rays = true + noise
        return point_rays

    def moved_camera_rays(self, features: torch.Tensor, batch: dict) -> torch.Tensor:
        """Rays [B, K, 6] at the query's keypoints of its true camera (``camera_params``
        [B, 4] from ``RayMapCollate``) moved by Gaussian noise of std ``ray_camera_noise``."""
        return noisy_camera_rays(
            batch.get("camera_params"), self.cfg.small.ray_camera_noise,
            self.ray_estimator.points(features), self.cfg.image_size, self.cfg.obs_mode == "rgb",
        )  # fmt: skip

    def estimate_rays(
        self,
        features: torch.Tensor,
        context: ContextCache | None,
        clips_camera: torch.Tensor | None = None,
    ):
        """Query features [B, F] -> estimated rays [B, K, 6], from the clips where the
        model has them (``ray_estimate``); ``clips_camera`` [B, 4] replaces parts of a
        "camera" estimate (``RayEstimator.forward``)."""
        if context is None or context.clip_motion is None:
            return self.ray_estimator(features, clips_camera=clips_camera)
        return self.ray_estimator(
            features, context.clip_motion, context.clip_moves, context.clip_valid, clips_camera
        )
