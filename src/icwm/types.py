"""Typed structures that cross module boundaries (data -> models -> policy -> serve).

Observation tensors are either RGB images or keypoints, depending on the env's
observation mode, and every consumer treats them opaquely as ``obs``:

- ``rgb``:       uint8 ``[..., H, W, 3]`` in numpy, ``[..., 3, H, W]`` in torch batches.
- ``keypoints``: float32 ``[..., K, 2]`` pixel coordinates normalised to [-1, 1].

Actions are 7-D in the LIBERO layout ``(dx, dy, dz, droll, dpitch, dyaw, gripper)`` in
the robot base frame, in [-1, 1]; gripper -1 open, +1 close.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

import numpy as np

ACTION_DIM = 7

# Choice sets that several layers share (envs, models, policy, eval, the CLI's flags), as
# Literals so ``--help`` lists them; the runtime tuples derive from them (get_args).
ObsMode = Literal["rgb", "keypoints"]  # see the module docstring
OBS_MODES: tuple[str, ...] = get_args(ObsMode)
# Context ablations at test time (what each does: icwm.models.ablations); the pipeline
# runs the ContextAblations against "none", the unablated model.
ContextAblation = Literal["no_actions", "no_images", "no_context", "false_context"]
Ablation = Literal["none", ContextAblation]
CONTEXT_ABLATIONS: tuple[str, ...] = get_args(ContextAblation)
ABLATIONS: tuple[str, ...] = get_args(Ablation)


@dataclasses.dataclass
class ClipPool:
    """Interaction clips ``(o_start, a, o_end)`` recorded under one configuration psi.

    start_obs:  [M, ...obs]   observation before the clip's action(s)
    actions:    [M, K, 7]     the K executed actions between the two frames
    end_obs:    [M, ...obs]   observation after them
    psi:        SystemConfig.to_dict() of the configuration they were recorded under
    """

    start_obs: np.ndarray
    actions: np.ndarray
    end_obs: np.ndarray
    psi: dict[str, Any]

    def __post_init__(self) -> None:
        m = len(self.start_obs)
        if len(self.actions) != m or len(self.end_obs) != m:
            raise ValueError(
                f"ClipPool parts disagree in length: start_obs {len(self.start_obs)}, "
                f"actions {len(self.actions)}, end_obs {len(self.end_obs)}"
            )
        if self.actions.ndim != 3 or self.actions.shape[-1] != ACTION_DIM:
            raise ValueError(f"actions must be [M, K, {ACTION_DIM}], got {self.actions.shape}")
        if self.start_obs.shape != self.end_obs.shape:
            raise ValueError(
                f"start_obs {self.start_obs.shape} and end_obs {self.end_obs.shape} differ"
            )

    def __len__(self) -> int:
        return len(self.start_obs)

    def sample(self, n: int, rng: np.random.Generator) -> ClipPool:
        """``n`` clips drawn without replacement (with replacement if the pool is smaller)."""
        idx = rng.choice(len(self), size=n, replace=len(self) < n)
        return ClipPool(self.start_obs[idx], self.actions[idx], self.end_obs[idx], self.psi)


# Keys of one training sample (icwm.data datasets yield dicts with these; a collate stacks
# them into a batch with a leading B). Actions are raw (un-normalised, in [-1, 1]); the
# model's tokenizer turns "actions" into target tokens.
SAMPLE_KEYS: dict[str, str] = {
    "query_obs": "[3, H, W] uint8 image or [K, 2] float32 keypoints: the current observation",
    "context_start": "[N, ...obs] observations at the start of each context clip",
    "context_actions": "[N, Kc, 7] float32 executed actions of each clip",
    "context_end": "[N, ...obs] observations at the end of each clip",
    "context_mask": "[N] bool, False for padding clips",
    "instruction": "str, the task's language instruction",
    "camera": "[2] float32 (azimuth_deg, elevation_deg): the EXP oracle's extra input",
    "proprio": "[P] float32 end-effector pose and gripper (unused unless enabled)",
    "actions": "[T, 7] float32 target action chunk",
    "psi_key": "str, SystemConfig.key of the sample's configuration",
}
