"""OpenVLA-style cleaning of demonstrations.

Failed episodes are dropped. Within an episode a step is a no-op, and dropped, when its
motion part is (near) zero, ``||a[:-1]|| < 1e-4``, *and* its gripper command equals that
of the last step that was kept. Comparing with the last kept step (not the previous raw
step) matters: a run of zero-motion steps that changes the gripper command keeps its
first step, because that is the one that actually closes or opens the gripper.
"""

from __future__ import annotations

import dataclasses

import numpy as np

NOOP_EPS = 1e-4


@dataclasses.dataclass(frozen=True)
class CleaningCounts:
    """What cleaning dropped, for the collect report."""

    episodes_in: int = 0
    episodes_failed: int = 0
    steps_in: int = 0
    steps_noop: int = 0

    def __add__(self, other: CleaningCounts) -> CleaningCounts:
        pairs = zip(dataclasses.astuple(self), dataclasses.astuple(other), strict=True)
        return CleaningCounts(*(a + b for a, b in pairs))

    def summary(self) -> str:
        kept = self.episodes_in - self.episodes_failed
        return (
            f"episodes: {self.episodes_in} run, {self.episodes_failed} failed and dropped, "
            f"{kept} kept; no-op steps dropped: {self.steps_noop} of {self.steps_in} "
            "in kept episodes"
        )


def noop_keep_indices(actions: np.ndarray, eps: float = NOOP_EPS) -> np.ndarray:
    """actions [L, 7] -> int64 indices of the steps to keep (ascending).

    Before any step is kept there is no gripper command to compare with, so a motionless
    step there is dropped whatever its gripper says (OpenVLA's rule for the first step).
    """
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] < 2:
        raise ValueError(f"actions must be [L, D>=2], got {actions.shape}")
    motion = np.linalg.norm(actions[:, :-1], axis=1)
    keep: list[int] = []
    for t in range(len(actions)):
        still = motion[t] < eps
        if still and (not keep or actions[t, -1] == actions[keep[-1], -1]):
            continue
        keep.append(t)
    return np.asarray(keep, dtype=np.int64)


def clean_episode(
    actions: np.ndarray, success: bool, eps: float = NOOP_EPS
) -> tuple[np.ndarray | None, CleaningCounts]:
    """Kept step indices (None if the episode is dropped as failed) and the counts."""
    if not success:
        return None, CleaningCounts(episodes_in=1, episodes_failed=1)
    keep = noop_keep_indices(actions, eps)
    return keep, CleaningCounts(
        episodes_in=1, steps_in=len(actions), steps_noop=len(actions) - len(keep)
    )
