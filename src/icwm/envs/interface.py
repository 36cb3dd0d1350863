"""The interface every native icwm simulator offers (``TabletopEnv``, ``LiberoEnv``).

``Env`` is a runtime-checkable ``typing.Protocol``: an env does not inherit from it, it
has these members with these parameters (``tests/envs/test_interface.py`` checks both
envs, so a rename in one of them fails there). Everything above ``envs/`` that drives an
env (evaluation, probing, experts, data rendering, the gym wrappers) is written against
it. ``missing_members(cls)`` names what a class lacks or declares with other parameters.

Conventions shared by every env (each env's module docstring adds its specifics):

- observation dict: ``"image"`` [S, S, 3] uint8 (obs_mode ``rgb``), ``"wrist_image"``
  [S, S, 3] uint8 (wrist camera on), ``"keypoints"`` [K, 2] float32 (obs_mode
  ``keypoints``; normalised image coordinates, row 0 the end-effector), ``"proprio"`` [8]
  float32 (every mode)
- actions [7] float32 in [-1, 1]: ``(dx, dy, dz, droll, dpitch, dyaw, gripper)``, gripper
  -1 open / +1 close
- poses in the robot base frame, ``[x, y, z, qw, qx, qy, qz]``
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from icwm.envs.psi import CameraConfig, SystemConfig


@runtime_checkable
class Env(Protocol):
    """A simulator with a configurable system configuration psi (camera + morphology)."""

    cfg: Any  # the env's frozen config: image_size, obs_mode, wrist_camera, psi, ...
    max_steps: int  # the task's step limit: step() truncates after this many steps
    steps: int  # steps since the last reset

    @property
    def task(self) -> str:
        """The task's name (the key of its registry)."""
        ...

    @property
    def instruction(self) -> str:
        """The task's language instruction."""
        ...

    @property
    def psi(self) -> SystemConfig:
        """The current system configuration (third-person camera, morphology)."""
        ...

    def reset(
        self, seed: int | None = None, init_state: Any = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A new episode: a layout drawn from ``seed``, or the task's fixed initial state
        ``init_state`` (an index; LIBERO also takes a flat state [S]) -> (obs, info)."""
        ...

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One control step of action [7] -> (obs, reward, terminated, truncated, info);
        ``info["success"]`` is the task's success, which terminates."""
        ...

    def observe(self) -> dict[str, np.ndarray]:
        """The observation dict of the current state (what reset/step return)."""
        ...

    def check_success(self) -> bool:
        """Whether the current state solves the task."""
        ...

    def get_state(self) -> np.ndarray:
        """Flat float64 [S]: everything ``set_state`` needs to restore this instant."""
        ...

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state [S] from ``get_state`` (or a demo file's ``states`` row)."""
        ...

    def set_camera(self, camera: CameraConfig) -> None:
        """Move the third-person camera (no scene rebuild)."""
        ...

    def render_views(
        self, cameras: Sequence[CameraConfig | SystemConfig], mode: str = "rgb"
    ) -> np.ndarray:
        """The current state from V cameras: [V, S, S, 3] uint8 (``rgb``) or [V, K, 2]
        float32 (``keypoints``)."""
        ...

    def keypoint_world(self) -> np.ndarray:
        """[K, 3] world points behind the keypoints: the end-effector, then the objects."""
        ...

    def keypoints(self, camera: CameraConfig) -> np.ndarray:
        """[K, 2] float32: ``keypoint_world`` projected by ``camera`` (normalised)."""
        ...

    def proprio(self) -> np.ndarray:
        """[8] float32 proprioception (the observation's ``"proprio"``)."""
        ...

    def ee_pose(self) -> np.ndarray:
        """[7] end-effector pose, base frame (what the robot's kinematics report)."""
        ...

    def tcp_pos(self) -> np.ndarray:
        """[3] true tool-centre-point position, base frame (privileged)."""
        ...

    def home_quat(self) -> np.ndarray:
        """[4] wxyz home orientation, base frame (what probe orientations are relative to)."""
        ...

    def object_poses(self) -> dict[str, np.ndarray]:
        """Object name -> [7] pose, base frame."""
        ...

    def workspace_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """([3], [3]) lower and upper corner of the reachable box, base frame."""
        ...

    def close(self) -> None:
        """Release renderers and the simulator."""
        ...


def _members(proto: type) -> dict[str, Any]:
    out = {}
    for name, value in vars(proto).items():
        if name.startswith("_"):
            continue
        if isinstance(value, property) or inspect.isfunction(value):
            out[name] = value
    return out


def _params(fn: Any) -> list[tuple[str, Any]]:
    sig = inspect.signature(fn)
    return [(p.name, p.kind) for p in sig.parameters.values()]


def missing_members(cls: type, proto: type = Env) -> list[str]:
    """What ``cls`` lacks of ``proto``'s methods and properties, or declares differently
    (a property as a method, other parameter names); [] when it conforms. The data
    attributes (``cfg``, ``max_steps``, ``steps``) are set in ``__init__``: check an instance with
    ``isinstance(env, Env)``."""
    problems = []
    for name, member in _members(proto).items():
        mine = inspect.getattr_static(cls, name, None)
        if mine is None:
            problems.append(f"{name}: missing")
        elif isinstance(member, property) != isinstance(mine, property):
            kind = "a property" if isinstance(member, property) else "a method"
            problems.append(f"{name}: should be {kind}")
        elif not isinstance(member, property) and _params(mine) != _params(member):
            problems.append(f"{name}: parameters {_params(mine)} != {_params(member)}")
    return problems
