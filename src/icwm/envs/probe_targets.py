"""Probe targets, numpy only: shared by the simulators' probing (``icwm.envs.probing``) and
the robot-side client (``icwm.client.robot``), so deployment clips move like training's.

A probe target's orientation is the robot's *home* orientation (its start pose, gripper
pointing down) composed with a small offset in the tool frame: a tilt of the tool axis
(the end-effector frame's local z axis, on every backend) by at most ``ORIENT_TILT``
radians in a uniformly drawn direction, then a turn about the tool axis of at most
``ORIENT_YAW``. So the tool axis of every target lies within ``strategy_tilt(strategy)``
of home's, whatever the absolute orientation of home is (identity on the tabletop, a
half turn about a horizontal axis on LIBERO's Panda). Strategies: ``random`` (position
and orientation), ``xy`` / ``z`` (those position axes, orientation home's), ``r``
(orientation only).

Rotations are [3, 3] matrices (conversions: ``icwm.geometry``, numpy only like this module).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from icwm.geometry import rot_from_rotvec

ProbeStrategy = Literal["random", "xy", "z", "r"]  # see the module docstring
PROBE_STRATEGIES: tuple[str, ...] = get_args(ProbeStrategy)
ORIENT_TILT = 0.35  # max angle (rad) between a target's tool axis and home's
ORIENT_YAW = 0.8  # max turn (rad) about the tool axis


def check_strategy(strategy: str) -> None:
    if strategy not in PROBE_STRATEGIES:
        raise ValueError(
            f"unknown probe strategy {strategy!r}; valid: {', '.join(PROBE_STRATEGIES)}"
        )


def strategy_tilt(strategy: str) -> float:
    """How far (rad) a strategy's targets may tilt the tool axis away from home's."""
    check_strategy(strategy)
    return ORIENT_TILT if strategy in ("random", "r") else 0.0


def moves_position(strategy: str) -> tuple[bool, bool, bool]:
    """Which of x, y, z a strategy samples (the others keep the current value)."""
    check_strategy(strategy)
    return {
        "random": (True, True, True),
        "xy": (True, True, False),
        "z": (False, False, True),
        "r": (False, False, False),
    }[strategy]


def tool_axis_angle(rot: np.ndarray, home_rot: np.ndarray) -> float:
    """Angle (rad) between the tool axes (local z) of two orientations [3, 3]; atan2 of
    sine and cosine, accurate near 0 where arccos of the dot product is off by 1e-8."""
    a, b = np.asarray(rot)[:, 2], np.asarray(home_rot)[:, 2]
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


# -- sampling --------------------------------------------------------------------------------
def tilt_offset(
    rng: np.random.Generator, max_tilt: float = ORIENT_TILT, max_yaw: float = ORIENT_YAW
) -> np.ndarray:
    """A tool-frame offset [3, 3]: tilt by an angle in [0, max_tilt] (uniform over the
    disc of tilt vectors) about a horizontal tool-frame axis, then a turn in
    [-max_yaw, max_yaw] about the tool axis."""
    direction = rng.uniform(0.0, 2.0 * np.pi)
    angle = max_tilt * np.sqrt(rng.uniform())
    tilt = rot_from_rotvec(angle * np.array([np.cos(direction), np.sin(direction), 0.0]))
    return tilt @ rot_from_rotvec([0.0, 0.0, rng.uniform(-max_yaw, max_yaw)])


def target_rotation(home_rot: np.ndarray, strategy: str, rng: np.random.Generator) -> np.ndarray:
    """The orientation [3, 3] of a probe target: home [3, 3] composed with a small
    tool-frame offset (``random``, ``r``); home itself (``xy``, ``z``)."""
    home_rot = np.asarray(home_rot, np.float64)
    if strategy_tilt(strategy) > 0.0:
        return home_rot @ tilt_offset(rng)
    return home_rot.copy()


def target_position(
    lo: np.ndarray,
    hi: np.ndarray,
    current_pos: np.ndarray,
    strategy: str,
    rng: np.random.Generator,
) -> np.ndarray:
    """A probe target's position [3]: the strategy's axes uniform in the box ``lo``/``hi``
    [3], the others the current value; z raised to the box's floor (probing stays above
    the task objects)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (lo <= hi).all():
        raise ValueError(f"workspace box needs lo <= hi, both [3]; got {lo}, {hi}")
    pos = np.asarray(current_pos, np.float64).copy()
    sampled = rng.uniform(lo, hi)
    mask = np.array(moves_position(strategy))
    pos[mask] = sampled[mask]
    pos[2] = max(pos[2], lo[2])
    return pos
