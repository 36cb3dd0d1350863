"""Noticing that the system changed: a detector on the prediction error of clips.

Every executed action chunk is itself an interaction clip ``(o_s, a, o_e)`` under the
*current* configuration. Under a fixed camera the end-effector's image displacement is
close to a linear function of the commanded base-frame displacement (the sum of the
chunk's position actions); a new viewpoint changes that map (a 90-degree move rotates it).
The detector fits the map on the probe pool, scores each executed chunk by its residual,
and fires when ``patience`` consecutive chunks exceed ``factor`` x the pool's own
leave-one-out residual. No model training is involved, so MV and ICWM use the same one.

Features: keypoint observations use the end-effector's image point (row 0); rgb ones the
policy's learned spatial-softmax keypoints (``model.obs_encoder.backbone``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from icwm.types import ClipPool


def obs_features(policy, obs: np.ndarray) -> np.ndarray:
    """Observations [M, ...] in env layout -> features [M, F] the detector compares."""
    from icwm.policy.icwm_policy import to_model_obs

    obs = np.asarray(obs)
    if policy.cfg.obs_mode == "keypoints":
        return obs[:, 0, :].astype(np.float64)  # the end-effector's image point
    with torch.no_grad():
        images = to_model_obs(obs, "rgb")
        return policy.model.obs_encoder.backbone(images).double().numpy()


def _design(actions: np.ndarray) -> np.ndarray:
    """[M, Kc, 7] -> [M, 4]: commanded displacement (sum of position actions) and a bias."""
    move = np.asarray(actions, np.float64)[:, :, :3].sum(1)
    return np.hstack([move, np.ones((len(move), 1))])


@dataclasses.dataclass
class ChangeDetector:
    weights: np.ndarray  # [4, F]
    threshold: float  # residual above which a chunk counts as surprising
    patience: int
    streak: int = 0

    @classmethod
    def fit(cls, policy, pool: ClipPool, factor: float = 3.0, patience: int = 2,
            ridge: float = 1e-3) -> ChangeDetector:  # fmt: skip
        x = _design(pool.actions)
        y = obs_features(policy, pool.end_obs) - obs_features(policy, pool.start_obs)
        gram = x.T @ x + ridge * np.eye(x.shape[1])
        weights = np.linalg.solve(gram, x.T @ y)
        # Leave-one-out residuals (closed form via the hat matrix): the error on a clip
        # the fit did not see, i.e. what a new clip under the same psi should score.
        hat = np.einsum("ij,jk,ik->i", x, np.linalg.inv(gram), x)
        loo = (y - x @ weights) / np.clip(1 - hat, 1e-3, None)[:, None]
        rms = float(np.sqrt((loo**2).mean(1)).mean())
        return cls(weights, factor * max(rms, 1e-4), patience)

    def residual(self, policy, start_obs, actions, end_obs) -> float:
        """RMS residual of one clip (start_obs, actions [Kc, 7], end_obs)."""
        x = _design(np.asarray(actions)[None])
        dy = obs_features(policy, end_obs[None]) - obs_features(policy, start_obs[None])
        return float(np.sqrt(((dy - x @ self.weights) ** 2).mean()))

    def update(self, policy, start_obs, actions, end_obs) -> bool:
        """Score one executed chunk; True when the change is noticed (then reset)."""
        surprised = self.residual(policy, start_obs, actions, end_obs) > self.threshold
        self.streak = self.streak + 1 if surprised else 0
        if self.streak >= self.patience:
            self.streak = 0
            return True
        return False
