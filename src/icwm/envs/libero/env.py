"""A LIBERO task with the tabletop env's interface and a movable agentview camera.

``make_env("libero", task="libero_object:0", ...)`` builds one (fields of ``LiberoConfig``).

Observation dict (every mode has ``proprio``):

- ``"image"``       [S, S, 3] uint8 agentview under ``psi.camera`` (``obs_mode="rgb"``),
  rendered at ``render_size``, turned by ``image_convention`` (default ``rot180``, as the
  harnesses), resized to ``image_size`` (S; default 256 -> 224)
- ``"wrist_image"`` [S, S, 3] uint8 eye-in-hand camera (``wrist_camera=True``, rgb only)
- ``"keypoints"``   [K, 2] float32 (``obs_mode="keypoints"``): the end-effector, then every
  object of the task (``object_names``), projected into the image of the same convention
- ``"proprio"``     [8] float32 in the harnesses' layout: end-effector position (world, 3),
  its orientation as an axis-angle (3), the two finger joint positions (2)

Actions [7] are LIBERO's: OSC_POSE deltas in [-1, 1] (x 0.05 m, rotation 0.5 rad per step,
world frame = robot base axes), gripper -1 open / +1 close, 20 Hz. Poses returned by
``ee_pose``, ``object_poses`` and ``workspace_bounds`` are in the robot base frame,
``[x, y, z, qw, qx, qy, qz]``. ``get_state``/``set_state`` use LIBERO's flattened MuJoCo
state ``[time, qpos, qvel]`` (what ``set_init_state`` and the demo files' ``states`` hold).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import types
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from icwm.envs.libero import camera as cam_lib
from icwm.envs.libero.multisample import set_offscreen_samples
from icwm.envs.libero.suites import get_task, import_libero, init_states
from icwm.envs.psi import CameraConfig, Morphology, SystemConfig
from icwm.geometry import quat_from_rot

NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
DEFAULT_PSI = SystemConfig(camera=CameraConfig(azimuth_deg=0.0))  # LIBERO's own agentview
MAX_POS_STEP, MAX_ROT_STEP = 0.05, 0.5  # OSC_POSE output limits per unit action
# Reachable region the workspace box is cut to (metres from the scene centre, world frame).
REGION_HALF_XY, REGION_HEIGHT, MAX_TILT = 0.35, 0.45, 0.6
PANDA_HOME = (0.0, math.pi / 16, 0.0, -math.pi / 2 - math.pi / 3, 0.0, math.pi - 0.2, math.pi / 4)


@dataclasses.dataclass(frozen=True)
class LiberoConfig:
    task: str  # "<suite>:<index>", e.g. "libero_object:0"
    image_size: int = 224
    render_size: int = 256
    obs_mode: Literal["rgb", "keypoints", "state"] = "rgb"
    wrist_camera: bool = True
    image_convention: str = "rot180"  # see camera.IMAGE_CONVENTIONS
    psi: SystemConfig = DEFAULT_PSI
    settle_steps: int = 10  # no-op steps after every reset (objects settle; harness wait)
    max_steps: int | None = None  # None: the suite's limit (Spatial 220 ... Long 520)
    hard_reset: bool = False  # True rebuilds the scene on every reset (LIBERO's default, slow)
    # True: images are rendered when first read (lazy_obs.LazyObs), so steps whose
    # observation nobody reads (inside an executed chunk, inside a probe) render nothing.
    lazy_images: bool = False
    # Multisample anti-aliasing of the offscreen renderer. None: off at render_size <= 128
    # (on Mesa's software renderer 4x multisampling doubles a LIBERO frame's cost, and at
    # the CPU presets' 64 px the policy trains and is evaluated on the same aliased images),
    # else the scene's own (4, the official look at the paper's 224-256 px).
    multisample: int | None = None

    def __post_init__(self) -> None:
        if self.obs_mode not in ("rgb", "keypoints", "state"):
            raise ValueError(f"unknown obs_mode {self.obs_mode!r}; valid: rgb, keypoints, state")
        if self.image_convention not in cam_lib.IMAGE_CONVENTIONS:
            raise ValueError(
                f"unknown image_convention {self.image_convention!r}; "
                f"valid: {', '.join(cam_lib.IMAGE_CONVENTIONS)}"
            )
        if not 16 <= self.image_size <= 1024 or not 16 <= self.render_size <= 1024:
            raise ValueError("image_size and render_size must be in [16, 1024]")
        if self.psi.morphology != Morphology():
            raise ValueError(
                "LIBERO's Panda has a fixed morphology; psi.morphology must be the default, "
                f"got {self.psi.morphology}"
            )
        if self.settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0, got {self.settle_steps}")
        if self.multisample is not None and not 0 <= self.multisample <= 16:
            raise ValueError(f"multisample must be None or in [0, 16], got {self.multisample}")

    def offscreen_samples(self) -> int | None:
        """The multisample count to render with; None: leave the scene's own."""
        if self.multisample is not None:
            return self.multisample
        return 0 if self.render_size <= 128 else None


class LiberoEnv:
    """See the module docstring for the obs/action layout."""

    def __init__(self, cfg: LiberoConfig) -> None:
        self.cfg = cfg
        self.spec = get_task(cfg.task)
        _, _, offscreen_env = import_libero()
        self.env = offscreen_env(
            bddl_file_name=self.spec.bddl_file,
            camera_heights=cfg.render_size,
            camera_widths=cfg.render_size,
            use_camera_obs=False,  # we render only what is asked, at the psi camera
            hard_reset=cfg.hard_reset,
            horizon=1_000_000,  # our step limit applies, not robosuite's
        )
        self.max_steps = cfg.max_steps if cfg.max_steps is not None else self.spec.max_steps
        self._psi = cfg.psi
        self._gripper = -1.0
        self.steps = 0
        self._version = 0  # bumped by every step / reset / set_state (lazy observations)
        # What probing (icwm.envs.probing) reads off a controller: step sizes, gripper.
        self.controller = types.SimpleNamespace(
            cfg=types.SimpleNamespace(max_pos_step=MAX_POS_STEP, max_rot_step=MAX_ROT_STEP),
            gripper=self._gripper,
        )
        self._bind_sim()

    def _bind_sim(self) -> None:
        """Look up ids and the default camera (again after a hard reset rebuilt the model)."""
        inner = self.env.env
        self._sim = inner.sim
        m = self._sim.model
        self._cam_id = m.camera_name2id("agentview")
        self._wrist_id = m.camera_name2id("robot0_eye_in_hand")
        self._cam0 = (m.cam_pos[self._cam_id].copy(), m.cam_quat[self._cam_id].copy())
        self._pivot = np.asarray(inner.workspace_offset, dtype=np.float64)
        robot = inner.robots[0]
        self._eef = robot.eef_site_id
        self._finger_adr = np.asarray(robot._ref_gripper_joint_pos_indexes)
        self._arm_adr = np.asarray(robot._ref_joint_pos_indexes)
        self._base = self._sim.data.body_xpos[m.body_name2id("robot0_base")].copy()
        self._bodies = dict(inner.obj_body_id)
        self._scene_samples = m._model.vis.quality.offsamples  # the scene's own, as built
        self._set_multisample()
        self.set_camera(self._psi.camera)

    def _set_multisample(self) -> None:
        """Apply ``cfg.multisample`` (None: the scene's own count, read in ``_bind_sim``)."""
        samples = self.cfg.offscreen_samples()
        set_offscreen_samples(self._sim, self._scene_samples if samples is None else samples)

    # -- properties ---------------------------------------------------------------------
    @property
    def task(self) -> str:
        return self.spec.task_id

    @property
    def instruction(self) -> str:
        return self.spec.instruction

    @property
    def psi(self) -> SystemConfig:
        return self._psi

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(self._bodies)

    def camera_pose(self, camera: CameraConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World (pos [3], quat wxyz [4]) of the agentview under ``camera`` (default psi's)."""
        camera = camera if camera is not None else self._psi.camera
        return cam_lib.orbit_pose(*self._cam0, self._pivot, camera)

    def set_camera(self, camera: CameraConfig) -> None:
        """Move the agentview camera (model fields only: no scene rebuild)."""
        self._version += 1
        self._place_camera(camera)
        self._psi = dataclasses.replace(self._psi, camera=camera)

    def _place_camera(self, camera: CameraConfig) -> None:
        pos, quat = self.camera_pose(camera)
        m = self._sim.model
        m.cam_pos[self._cam_id], m.cam_quat[self._cam_id] = pos, quat
        m.cam_fovy[self._cam_id] = camera.fovy_deg
        # Renders read the derived world pose (cam_xpos/cam_xmat): recompute just those.
        import mujoco

        mujoco.mj_camlight(m._model, self._sim.data._data)

    # -- reset / step ---------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, init_state: int | np.ndarray | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The task's fixed initial state ``init_state`` (index 0..49, or a flattened state
        array); None: a fresh layout from LIBERO's own sampler (seeded by ``seed``). Then
        ``settle_steps`` no-op steps, as the harnesses' wait and OpenVLA's replay do."""
        if seed is not None:
            self.env.seed(int(seed))
            np.random.seed(int(seed) % 2**32)  # noqa: NPY002 - LIBERO's samplers use it
        self._version += 1
        self.env.reset()
        # robosuite's soft reset keeps the gripper's rate-limited command (current_action)
        # from the last episode, so the same seed would replay differently; a rebuilt scene
        # starts it at zero, and so does every reset here.
        for robot in self.env.env.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        if self.cfg.hard_reset:
            self._bind_sim()
        else:
            self._place_camera(self._psi.camera)
        if init_state is not None:
            state = init_state
            if np.ndim(init_state) == 0:
                states = init_states(self.task)
                if not 0 <= int(init_state) < len(states):
                    raise ValueError(
                        f"init_state must be in [0, {len(states) - 1}], got {init_state}"
                    )
                state = states[int(init_state)]
            self.set_state(state)
        self._gripper = -1.0
        for _ in range(self.cfg.settle_steps):
            self.env.step(NOOP)
        self.steps = 0
        self._home = self.ee_pose()[3:]  # probing's reference orientation (pointing down)
        return self._obs(), {"success": self.check_success(), "seed": seed}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        from icwm.envs.tabletop import validate_action

        action = validate_action(action)
        self._gripper = float(action[6])
        self.controller.gripper = self._gripper
        self._version += 1
        self.env.step(action)
        self.steps += 1
        success = self.check_success()
        truncated = self.steps >= self.max_steps and not success
        return self._obs(), float(success), success, truncated, {"success": success}

    def check_success(self) -> bool:
        return bool(self.env.check_success())

    # -- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """[1 + nq + nv] float64: LIBERO's flattened MuJoCo state (time, qpos, qvel)."""
        return np.asarray(self.env.get_sim_state(), dtype=np.float64).copy()

    def set_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64)
        m = self._sim.model
        want = 1 + m.nq + m.nv
        if state.shape != (want,):
            raise ValueError(f"state must have shape ({want},) for this task, got {state.shape}")
        self._version += 1
        self.env.set_state(state)
        self._sim.forward()

    # -- observations -------------------------------------------------------------------
    def observe(self) -> dict[str, np.ndarray]:
        return self._obs()

    def _obs(self):
        """A dict, or with ``lazy_images`` a LazyObs (the same keys, images on read)."""
        cams = {}
        if self.cfg.obs_mode == "rgb":
            cams["image"] = "agentview"
            if self.cfg.wrist_camera:
                cams["wrist_image"] = "robot0_eye_in_hand"
        obs: dict[str, np.ndarray] = {}
        if self.cfg.obs_mode == "keypoints":
            obs["keypoints"] = self.keypoints(self._psi.camera)
        obs["proprio"] = self.proprio()
        if self.cfg.lazy_images and cams:
            from icwm.envs.lazy_obs import LazyObs

            lazy = {k: functools.partial(self._render, c) for k, c in cams.items()}
            return LazyObs(obs, lazy, lambda: self._version)
        return {**{k: self._render(c) for k, c in cams.items()}, **obs}

    def _render(self, camera_name: str) -> np.ndarray:
        size = self.cfg.render_size
        raw = self._sim.render(width=size, height=size, camera_name=camera_name)
        img = cam_lib.apply_convention(raw, self.cfg.image_convention)
        return cam_lib.resize(img, self.cfg.image_size)

    def keypoint_world(self) -> np.ndarray:
        """[K, 3] world points behind the keypoints: end-effector, then object_names."""
        d = self._sim.data
        return np.array([d.site_xpos[self._eef]] + [d.xpos[i] for i in self._bodies.values()])

    def keypoints(self, camera: CameraConfig) -> np.ndarray:
        pos, quat = self.camera_pose(camera)
        pts = cam_lib.project(
            pos, quat, camera.fovy_deg, self.keypoint_world(), self.cfg.image_convention
        )
        return pts.astype(np.float32)

    def proprio(self) -> np.ndarray:
        d = self._sim.data
        rot = d.site_xmat[self._eef].reshape(3, 3)
        return np.concatenate(
            [d.site_xpos[self._eef], _axis_angle(rot), d.qpos[self._finger_adr]]
        ).astype(np.float32)

    def render_views(
        self, cameras: Sequence[CameraConfig | SystemConfig], mode: str = "rgb"
    ) -> np.ndarray:
        """Every camera for the current state: [V, S, S, 3] uint8 (``rgb``) or [V, K, 2]
        float32 (``keypoints``). The psi camera is put back afterwards."""
        cams = [c.camera if isinstance(c, SystemConfig) else c for c in cameras]
        if mode == "keypoints":
            return np.stack([self.keypoints(c) for c in cams])
        if mode != "rgb":
            raise ValueError(f"unknown render mode {mode!r}; valid: rgb, keypoints")
        try:
            out = []
            for c in cams:
                self._place_camera(c)
                out.append(self._render("agentview"))
            return np.stack(out)
        finally:
            self._place_camera(self._psi.camera)

    # -- poses (base frame) -------------------------------------------------------------------
    def ee_pose(self) -> np.ndarray:
        d = self._sim.data
        rot = d.site_xmat[self._eef].reshape(3, 3)
        return np.concatenate([d.site_xpos[self._eef] - self._base, quat_from_rot(rot)])

    def tcp_pos(self) -> np.ndarray:
        return self.ee_pose()[:3]

    def home_quat(self) -> np.ndarray:
        """[4] wxyz, base frame: the end-effector orientation after the last reset (the
        Panda's start pose, gripper pointing down); probe orientations are relative to it
        (``icwm.envs.probing``)."""
        home = getattr(self, "_home", None)
        return (home if home is not None else self.ee_pose()[3:]).copy()

    def object_poses(self) -> dict[str, np.ndarray]:
        d = self._sim.data
        return {
            n: np.concatenate([d.xpos[i] - self._base, d.xquat[i]]) for n, i in self._bodies.items()
        }

    def workspace_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Reachable box of the end-effector in the base frame (see ``_workspace``)."""
        m = self._sim.model
        lo, hi = _workspace(m._model, tuple(self._arm_adr), self._eef, tuple(self._pivot))
        return lo - self._base, hi - self._base

    def reconfigure(self, cfg: LiberoConfig) -> LiberoEnv:
        """Adopt another config of the same task without rebuilding the scene (~20 s):
        observation mode, image and render size, cameras, psi, settle steps, limits."""
        if (cfg.task, cfg.hard_reset) != (self.cfg.task, self.cfg.hard_reset):
            raise ValueError(f"reconfigure keeps the scene: task {cfg.task!r} != {self.task!r}")
        self.cfg = cfg
        self.max_steps = cfg.max_steps if cfg.max_steps is not None else self.spec.max_steps
        self._set_multisample()
        self.set_camera(cfg.psi.camera)
        self._psi = cfg.psi
        return self

    def close(self) -> None:
        """Free the scene; a no-op for the process's shared env (``shared_env``), which
        later users reconfigure instead of rebuilding."""
        if getattr(self, "shared", False):
            return
        with contextlib.suppress(Exception):  # robosuite's EGL teardown may fail harmlessly
            self.env.close()


_SHARED: dict[str, LiberoEnv] = {}


def shared_env(cfg: LiberoConfig) -> LiberoEnv:
    """This process's one LIBERO scene, reconfigured to ``cfg`` (built, replacing the
    previous task's, when the task changes). Collection, replay, rendering, probing and
    evaluation in one process then pay the scene build once per task, not once per
    stage and camera. ``close()`` on it does nothing; ``release_shared()`` frees it."""
    env = _SHARED.get("env")
    if env is not None and (env.cfg.task, env.cfg.hard_reset) == (cfg.task, cfg.hard_reset):
        return env.reconfigure(cfg)
    release_shared()
    env = LiberoEnv(cfg)
    env.shared = True
    _SHARED["env"] = env
    return env


def release_shared() -> None:
    env = _SHARED.pop("env", None)
    if env is not None:
        env.shared = False
        env.close()


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> axis * angle [3] (robosuite's quat2axisangle, as the harnesses)."""
    q = quat_from_rot(rot)  # w >= 0
    s = math.sqrt(max(1.0 - q[0] * q[0], 0.0))
    if s < 1e-8:
        return np.zeros(3)
    return q[1:] * (2.0 * math.acos(min(q[0], 1.0)) / s)


@functools.lru_cache(maxsize=8)
def _workspace(model, arm_adr: tuple, eef_site: int, pivot: tuple) -> tuple[np.ndarray, np.ndarray]:
    """World box by forward kinematics over 6k uniform joint samples within the Panda's
    limits. Kept: end-effector within the region over the workspace (REGION_HALF_XY
    around the scene centre, 0..REGION_HEIGHT above it) with the tool within MAX_TILT of
    its start direction (pointing down); the box is the 1st-99th percentile per axis."""
    import mujoco

    data = mujoco.MjData(model)
    adr = np.asarray(arm_adr)
    jnt = [int(np.nonzero(model.jnt_qposadr == a)[0][0]) for a in adr]
    lo, hi = model.jnt_range[jnt, 0], model.jnt_range[jnt, 1]
    mujoco.mj_kinematics(model, data)
    rng = np.random.default_rng(0)
    data.qpos[adr] = PANDA_HOME  # reference tool axis: the home pose points it down
    mujoco.mj_kinematics(model, data)
    ref_axis = data.site_xmat[eef_site].reshape(3, 3)[:, 2].copy()
    pts = []
    for q in rng.uniform(lo, hi, size=(6000, len(adr))):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        axis = data.site_xmat[eef_site].reshape(3, 3)[:, 2]
        if axis @ ref_axis >= math.cos(MAX_TILT):
            pts.append(data.site_xpos[eef_site].copy())
    p = np.asarray(pts)
    c = np.asarray(pivot)
    keep = (np.abs(p[:, :2] - c[:2]) <= REGION_HALF_XY).all(1)
    keep &= (p[:, 2] >= c[2]) & (p[:, 2] <= c[2] + REGION_HEIGHT)
    if keep.sum() < 20:
        raise RuntimeError("workspace sampling kept too few poses; check the scene centre")
    return np.percentile(p[keep], 1, axis=0), np.percentile(p[keep], 99, axis=0)


def make_libero(**kwargs: Any) -> LiberoEnv:
    """``make_env("libero", task=..., ...)``: kwargs are LiberoConfig fields."""
    return LiberoEnv(LiberoConfig(**kwargs))
