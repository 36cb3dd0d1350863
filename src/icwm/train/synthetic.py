"""A self-contained synthetic ``reach`` in keypoints mode, for model tests and benchmarks.

Training-side (it reads the env's camera geometry, which models may not import):
``SyntheticReach`` makes batches, ``train_quick`` fits a model on them and
``rollout_success`` runs it in closed loop.

It mimics the tabletop's geometry without MuJoCo: an end-effector point and three colored
target points in the robot base frame, seen as their pixel projections through an orbit
camera at azimuth psi (``icwm.envs.psi.CameraConfig``). There is no base keypoint and no
proprio, so one observation does not reveal the azimuth: a context-free policy (MV) can
only guess the base-frame direction to the target, while EXP reads the angle and ICWM must
infer it from clips of random displacement steps (their before/after projections).

The scene is made *well posed*: given the camera, the keypoints determine the 3-D scene, so
the expert's action is a function of (keypoints, instruction, psi). One pixel is a ray, so
a free 3-D point is ambiguous in depth; hence the targets lie on the table (z = 0) and the
end-effector also shows its *shadow*, the vertical projection onto the table (the ray
through the shadow meets the table once, the ee lies on the vertical above it). Without
these cues (``table_targets=False, shadow_keypoint=False``: targets and ee anywhere in the
box) even an MLP given the fixed camera stalls at cosine ~0.82 to the expert's direction
(MSE 0.115 regressing it), and a transformer's token NLL sits on that floor. Positions are
drawn in a disc around the orbit centre, so their distribution does not hint at the
azimuth either (a square box is 90-degree symmetric, not rotation invariant).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from icwm.envs.psi import CameraConfig
from icwm.models.uniform import UniformTokenizer
from icwm.types import ACTION_DIM

__all__ = ["COLORS", "SyntheticReach", "UniformTokenizer", "expert_chunk", "rollout_success",
           "train_quick"]  # fmt: skip

COLORS = ("red", "green", "blue")
STEP_M = 0.05  # metres moved by a unit action
WORKSPACE_RADIUS = 0.25  # metres, positions in a disc around the orbit centre
WORKSPACE_HEIGHT = 0.25  # the ee's z in [0, WORKSPACE_HEIGHT]


def project(points: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """Base-frame points [..., 3] -> normalised pixel coordinates [..., 2] (x right, y down)."""
    eye = np.array(camera.position())
    forward = np.array(camera.lookat) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - eye
    depth = rel @ forward
    scale = 1.0 / (depth * math.tan(math.radians(camera.fovy_deg) / 2.0))
    return np.stack([(rel @ right) * scale, -(rel @ up) * scale], axis=-1).astype(np.float32)


def expert_chunk(ee: np.ndarray, target: np.ndarray, steps: int, clip: str = "norm") -> np.ndarray:
    """The expert's next ``steps`` actions [steps, 7] toward the target: ``norm``: straight,
    speed <= 1 (as the env's); ``box``: each axis clipped to [-1, 1] on its own."""
    out = np.zeros((steps, ACTION_DIM), dtype=np.float32)
    out[:, 6] = -1.0  # gripper open
    pos = ee.copy()
    for t in range(steps):
        delta = (target - pos) / STEP_M
        if clip == "box":
            out[t, :3] = np.clip(delta, -1.0, 1.0)
        else:
            out[t, :3] = delta / max(1.0, float(np.linalg.norm(delta)))
        pos = pos + out[t, :3] * STEP_M
    return out


@dataclasses.dataclass(frozen=True)
class SyntheticReach:
    n_context: int = 5
    clip_steps: int = 5
    chunk: int = 5
    elevation_deg: float = 35.0
    success_m: float = 0.02
    table_targets: bool = True  # targets on the table (z = 0), not anywhere in the box
    shadow_keypoint: bool = True  # also show the ee's vertical projection onto the table
    planar: bool = False  # ee, targets and every motion in the table plane (z = 0)
    n_targets: int = 3  # coloured targets; the instruction names one (1: no selection)
    expert_clip: str = "norm"  # expert_chunk's clip: "norm" or "box" (per axis)

    @property
    def n_keypoints(self) -> int:
        # end-effector first, (its shadow), then the targets
        return 1 + int(self.shadow_keypoint and not self.planar) + self.n_targets

    def camera(self, azimuth: float) -> CameraConfig:
        return CameraConfig(azimuth_deg=float(azimuth) % 360.0, elevation_deg=self.elevation_deg)

    def scenes(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> end-effectors [n, 3], targets [n, n_targets, 3], instructed target index [n]."""
        m = 1 + self.n_targets
        radius = WORKSPACE_RADIUS * np.sqrt(rng.uniform(size=(n, m)))  # uniform in the disc
        angle = rng.uniform(0.0, 2 * np.pi, size=(n, m))
        z = rng.uniform(0.0, WORKSPACE_HEIGHT, size=(n, m))
        if self.table_targets:
            z[:, 1:] = 0.0
        if self.planar:
            z[:] = 0.0
        points = np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=-1)
        return points[:, 0], points[:, 1:], rng.integers(self.n_targets, size=n)

    def observe(self, ee: np.ndarray, targets: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
        """ee [n, 3], targets [n, n_targets, 3], azimuths [n] -> keypoints [n, K, 2]."""
        parts = [ee[:, None]]
        if self.shadow_keypoint and not self.planar:
            parts.append((ee * np.array([1.0, 1.0, 0.0]))[:, None])
        points = np.concatenate([*parts, targets], axis=1)
        out = np.empty((*points.shape[:2], 2), dtype=np.float32)
        for az in np.unique(azimuths):
            rows = azimuths == az
            out[rows] = project(points[rows], self.camera(az))
        return out

    def clips(
        self, n: int, azimuths: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` probing clips per row of ``azimuths`` [B]: a random action held for
        clip_steps from a random start. -> start [B, n, K, 2], actions [B, n, Kc, 7], end."""
        b = len(azimuths)
        ee, targets, _ = self.scenes(b * n, rng)
        actions = np.zeros((b * n, self.clip_steps, ACTION_DIM), dtype=np.float32)
        actions[:, :, :3] = rng.uniform(-1.0, 1.0, size=(b * n, 1, 3))
        if self.planar:
            actions[:, :, 2] = 0.0
        actions[:, :, 6] = -1.0
        end = ee + actions[:, :, :3].sum(1) * STEP_M
        az = np.repeat(azimuths, n)
        start_obs = self.observe(ee, targets, az).reshape(b, n, self.n_keypoints, 2)
        end_obs = self.observe(end, targets, az).reshape(b, n, self.n_keypoints, 2)
        return start_obs, actions.reshape(b, n, self.clip_steps, ACTION_DIM), end_obs

    def batch(
        self,
        batch_size: int,
        azimuths: tuple[float, ...],
        rng: np.random.Generator,
        context_offset_deg: float = 0.0,
    ) -> dict:
        """A training batch (SAMPLE_KEYS, numpy). ``context_offset_deg=180``: false context."""
        az = rng.choice(np.asarray(azimuths, dtype=np.float64), size=batch_size)
        ee, targets, k = self.scenes(batch_size, rng)
        start, actions, end = self.clips(self.n_context, (az + context_offset_deg) % 360.0, rng)
        goal = targets[np.arange(batch_size), k]
        return {
            "query_obs": self.observe(ee, targets, az),
            "context_start": start,
            "context_actions": actions,
            "context_end": end,
            "context_mask": np.ones((batch_size, self.n_context), dtype=bool),
            "instruction": [f"reach the {COLORS[i]} block" for i in k],
            "camera": np.stack([az, np.full(batch_size, self.elevation_deg)], 1).astype(np.float32),
            "actions": np.stack(
                [
                    expert_chunk(e, g, self.chunk, self.expert_clip)
                    for e, g in zip(ee, goal, strict=True)
                ]
            ),
        }


def train_quick(
    model,
    env: SyntheticReach,
    azimuths: tuple[float, ...],
    steps: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    log_every: int = 0,
) -> list[float]:
    """A minimal AdamW loop for tests and trials (``icwm.train`` is the real one)."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    model.train()
    losses = []
    for step in range(steps):
        loss = model.loss(env.batch(batch_size, azimuths, rng))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(float(loss))
        if log_every and step % log_every == 0:
            print(f"step {step} loss {np.mean(losses[-log_every:]):.3f}", flush=True)
    model.eval()
    return losses


def rollout_success(
    model,
    env: SyntheticReach,
    azimuth: float,
    episodes: int = 50,
    ablation: str = "none",
    max_steps: int = 30,
    pool_size: int = 20,
    seed: int = 0,
) -> float:
    """Closed-loop success rate: execute each predicted chunk, success when the end-effector
    comes within ``env.success_m`` of the instructed target. Context: a probe pool of
    ``pool_size`` clips per episode, ``env.n_context`` resampled from it every step."""
    from icwm.models.ablations import apply_context_ablation

    rng = np.random.default_rng(seed)
    ee, targets, k = env.scenes(episodes, rng)
    goal = targets[np.arange(episodes), k]
    az = np.full(episodes, float(azimuth) % 360.0)
    offset = 180.0 if ablation == "false_context" else 0.0
    pool = env.clips(pool_size, (az + offset) % 360.0, rng)
    rows = np.arange(episodes)[:, None]
    success = np.zeros(episodes, dtype=bool)
    for _ in range(0, max_steps, env.chunk):
        pick = np.argsort(rng.random((episodes, pool_size)), axis=1)[:, : env.n_context]
        batch = {
            "query_obs": env.observe(ee, targets, az),
            "context_start": pool[0][rows, pick],
            "context_actions": pool[1][rows, pick],
            "context_end": pool[2][rows, pick],
            "instruction": [f"reach the {COLORS[i]} block" for i in k],
            "camera": np.stack([az, np.full(episodes, env.elevation_deg)], 1),
        }
        if ablation != "false_context":
            batch = apply_context_ablation(batch, ablation)
        for i, row in enumerate(model.generate(batch)):
            for a in np.asarray(model.tokenizer.decode(row)):
                if success[i]:
                    break
                ee[i] = ee[i] + np.clip(a[:3], -1, 1) * STEP_M
                success[i] = np.linalg.norm(ee[i] - goal[i]) < env.success_m
    return float(success.mean())
