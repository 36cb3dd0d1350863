"""The MuJoCo tabletop environment with a configurable system configuration psi.

Observation dict (every mode has ``proprio``):

- ``"image"``       [H, W, 3] uint8, third-person view of ``psi.camera`` (``obs_mode="rgb"``)
- ``"wrist_image"`` [H, W, 3] uint8, camera on the gripper (``wrist_camera=True``)
- ``"keypoints"``   [K, 2] float32 (``obs_mode="keypoints"``): what a perfect detector sees
  under ``psi.camera``, as normalised image coordinates (u right, v down, in [-1, 1]):
  row 0 the end-effector (true TCP, spacer included), then every scene object in
  ``scene.OBJECT_NAMES`` order (K = 9 for every task). No robot-base keypoint: without
  it (and without proprio) a single observation does not reveal the azimuth.
- ``"proprio"``     [8] float32: nominal TCP position in the base frame (3), its roll,
  pitch, yaw (3; zero = gripper pointing straight down, fingers along base y), the
  gripper opening (1, metres between the finger pads) and the last gripper command (1).

Actions [7] ``(dx, dy, dz, droll, dpitch, dyaw, gripper)`` in [-1, 1], base frame, are
scaled by ``ControllerConfig.max_pos_step`` / ``max_rot_step`` and executed by
``controller.IKController`` at ``control_hz`` with physics substeps. Gripper -1 opens,
+1 closes; grasps hold by friction. Poses (``ee_pose``, ``object_poses``,
``workspace_bounds``) are in the base frame, ``[x, y, z, qw, qx, qy, qz]``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import mujoco
import numpy as np

from icwm.envs.camera import ViewRenderer, project
from icwm.envs.controller import ControllerConfig, IKController, quat_from_rot
from icwm.envs.lazy_obs import LazyObs
from icwm.envs.psi import IMAGE_SIZES, CameraConfig, Morphology, SystemConfig
from icwm.envs.scene import (
    ARM_JOINTS,
    BASE_POS,
    FINGER_PAD,
    FREE_OBJECTS,
    OBJECT_NAMES,
    OBJECTS,
    TABLE_TEXTURES,
    scene_xml,
)
from icwm.envs.tasks import (
    LAYOUTS,
    LayoutName,
    disc_offset,
    get_task,
    init_states,
    place_success,
    push_success,
    reach_success,
    sample_layout,
)
from icwm.errors import UserError
from icwm.geometry import rpy_from_rot
from icwm.types import OBS_MODES, ObsMode

PROPRIO_DIM = 8
N_KEYPOINTS = 1 + len(OBJECT_NAMES)
_DOWN = np.eye(3)  # nominal-TCP rotation with the gripper pointing down (see scene.py)
SAFETY_LO, SAFETY_HI = np.array([-0.22, -0.32, 0.02]), np.array([0.26, 0.32, 0.40])
_Q_SEED = np.array([0.0, 0.35, 1.9, 0.9, 0.0, 0.0])  # elbow-up guess for the home IK


@dataclasses.dataclass(frozen=True)
class TabletopConfig:
    task: str
    image_size: int = 96
    obs_mode: ObsMode = "rgb"
    wrist_camera: bool = False
    psi: SystemConfig = SystemConfig()
    max_steps: int | None = None  # None: the task family's default
    distractors: int = 0
    table_texture: str = "default"
    control_hz: int = 20
    controller: ControllerConfig = ControllerConfig()
    # Demonstrations only: start the TCP up to this far from the layout's home in x and y
    # (z up to a third of it), drawn after the layout. Reach demos from home are ~5 steps
    # of nearly straight lines, so a policy that drifts leaves the data at once; spread
    # starts give longer demos through the states a policy drifts into. 0: the home pose
    # (the fixed initial states used for evaluation).
    start_spread_m: float = 0.0
    layout: LayoutName = "box"  # where objects are placed (icwm.envs.tasks)
    # True: step/reset return a LazyObs (icwm.envs.lazy_obs) whose images render when
    # read. Rendering is nearly all of a step's cost, and an evaluation reads one frame
    # each time it replans (every 2-5 steps) and probing one per clip of 5 steps. The
    # images are the same.
    lazy_images: bool = False

    def __post_init__(self) -> None:
        get_task(self.task)
        if self.layout not in LAYOUTS:
            raise UserError(f"unknown layout {self.layout!r}; valid: {', '.join(LAYOUTS)}")
        if not 0.0 <= self.start_spread_m <= 0.2:
            raise UserError(f"start_spread_m must be in [0, 0.2], got {self.start_spread_m}")
        if not IMAGE_SIZES[0] <= self.image_size <= IMAGE_SIZES[1]:
            raise UserError(f"image_size must be in {list(IMAGE_SIZES)}, got {self.image_size}")
        if self.obs_mode not in OBS_MODES:
            raise UserError(f"unknown obs_mode {self.obs_mode!r}; valid: {', '.join(OBS_MODES)}")
        if self.table_texture not in TABLE_TEXTURES:
            raise UserError(
                f"unknown table_texture {self.table_texture!r}; valid: {', '.join(TABLE_TEXTURES)}"
            )
        if not 1 <= self.control_hz <= 100:
            raise UserError(f"control_hz must be in [1, 100], got {self.control_hz}")


@functools.lru_cache(maxsize=16)
def _workspace(link_scale: float, max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Reachable box of the nominal TCP in the base frame, by forward kinematics over
    8k uniform joint samples within the limits. Kept: samples inside the cell's safety
    region over the table (``SAFETY_LO``/``SAFETY_HI``, world frame, as a real cell's
    configured limits) with the tool within ``max_tilt`` of pointing down (the
    controller's orientation limit); the box is the 1st-99th percentile per axis, so a
    few extreme poses do not stretch it. A shorter arm reaches less of the region."""
    model = mujoco.MjModel.from_xml_string(scene_xml(Morphology(link_scale=link_scale)))
    ctl = IKController(model)
    rng = np.random.default_rng(0)
    qs = rng.uniform(ctl.lo, ctl.hi, size=(8000, 6))
    fk = [ctl.fk(q) for q in qs]
    pos = np.array([p for p, _ in fk])
    up = np.array([r[2, 2] for _, r in fk])
    keep = np.all(pos >= SAFETY_LO, 1) & np.all(pos <= SAFETY_HI, 1) & (up >= np.cos(max_tilt))
    arr = pos[keep] - BASE_POS
    return np.percentile(arr, 1, axis=0), np.percentile(arr, 99, axis=0)


class TabletopEnv:
    """Gymnasium-style tabletop env. See the module docstring for the obs/action layout."""

    def __init__(self, cfg: TabletopConfig) -> None:
        self.cfg = cfg
        self.spec = get_task(cfg.task)
        self._psi = cfg.psi
        self.model = mujoco.MjModel.from_xml_string(
            scene_xml(cfg.psi.morphology, cfg.distractors, cfg.table_texture)
        )
        self.data = mujoco.MjData(self.model)
        self.n_substeps = max(1, round(1.0 / (cfg.control_hz * self.model.opt.timestep)))
        self.max_steps = cfg.max_steps if cfg.max_steps is not None else self.spec.max_steps
        self.controller = IKController(self.model, cfg.controller)
        lo, hi = self.workspace_bounds()
        self.controller.box_lo = lo + BASE_POS
        self.controller.box_hi = hi + BASE_POS
        self.controller.box_lo[2] = max(self.controller.box_lo[2], 0.015)
        self._views = ViewRenderer(self.model)
        m = self.model
        self._tcp = m.site("tcp").id
        self._tcp_nominal = m.site("tcp_nominal").id
        self._qadr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._finger_adr = [m.joint(f).qposadr[0] for f in ("finger_l", "finger_r")]
        self._bodies = {name: m.body(name).id for name in OBJECT_NAMES}
        self._mocap = {o.name: m.body_mocapid[m.body(o.name).id] for o in OBJECTS}
        self._free_adr = {o.name: m.joint(o.name).qposadr[0] for o in FREE_OBJECTS}
        self._free_adr.update(
            {f"distractor{i}": m.joint(f"distractor{i}").qposadr[0] for i in range(cfg.distractors)}
        )
        extra = [f"distractor{i}" for i in range(cfg.distractors)]
        self._pose_ids = {n: m.body(n).id for n in list(OBJECT_NAMES) + extra}
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._rng = np.random.default_rng()
        self.steps = 0
        self._version = 0  # bumped whenever what an observation shows may change
        self._home_q: dict[tuple, np.ndarray] = {}

    # -- properties ---------------------------------------------------------------------
    @property
    def task(self) -> str:
        return self.spec.name

    @property
    def instruction(self) -> str:
        return self.spec.instruction

    @property
    def psi(self) -> SystemConfig:
        return self._psi

    def set_camera(self, camera: CameraConfig) -> None:
        """Move the third-person camera (no scene rebuild)."""
        self._psi = dataclasses.replace(self._psi, camera=camera)
        self._version += 1

    # -- reset / step ---------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, init_state: int | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """New layout from ``seed`` (or the task's fixed ``init_state`` index, 0..49)."""
        if init_state is not None:
            seeds = init_states(self.task)
            if not 0 <= init_state < len(seeds):
                raise UserError(f"init_state must be in [0, {len(seeds) - 1}], got {init_state}")
            seed = seeds[init_state]
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        layout = sample_layout(self.spec, self._rng, self.cfg.distractors, self.cfg.layout)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for name, xy in layout.xy.items():
            yaw = layout.yaw[name]
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            if name in self._free_adr:
                a = self._free_adr[name]
                hh = next((o.half_height for o in OBJECTS if o.name == name), 0.015)
                d.qpos[a : a + 7] = [xy[0], xy[1], hh, *quat]
            else:
                mid = self._mocap[name]
                d.mocap_pos[mid] = [xy[0], xy[1], m.body_pos[self._bodies[name], 2]]
                d.mocap_quat[mid] = quat
        home = layout.home_tcp
        if self.cfg.start_spread_m > 0:
            spread = self.cfg.start_spread_m * np.array([1.0, 1.0, 1.0 / 3.0])
            offset = self._rng.uniform(-spread, spread)
            if self.cfg.layout == "disc":  # offsets of the layout's shape (see disc_offset)
                offset[:2] = disc_offset(self._rng, spread[0])
            home = home + offset
        q = self._home_joints(home)
        d.qpos[self._qadr] = q
        self.controller.reset(q)
        d.qpos[self._finger_adr] = self.controller.ctrl()[6]
        d.ctrl[:] = self.controller.ctrl()
        mujoco.mj_forward(m, d)
        for _ in range(20):  # let contacts settle before the first observation
            mujoco.mj_step(m, d)
        self._sync_kinematics()
        d.time = 0.0
        self.steps = 0
        self._version += 1
        return self._obs(), {"success": self.check_success(), "seed": seed}

    def _home_joints(self, tcp: np.ndarray) -> np.ndarray:
        key = tuple(np.round(tcp, 6))
        if key not in self._home_q:
            self._home_q[key] = self.controller.solve(_Q_SEED, tcp, _DOWN, iters=200)
        return self._home_q[key]

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = validate_action(action)
        self.controller.apply(action, self.data.site_xpos[self._tcp_nominal].copy())
        self.data.ctrl[:] = self.controller.ctrl()
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self._sync_kinematics()
        self.steps += 1
        self._version += 1
        success = self.check_success()
        truncated = self.steps >= self.max_steps and not success
        return self._obs(), float(success), success, truncated, {"success": success}

    def _sync_kinematics(self) -> None:
        """Positions-derived quantities of the *current* state. mj_step computes xpos,
        site_xpos, geom_xpos, cam_xpos ... at the start of a substep and then integrates,
        so after it they lag the state by one substep (a few mm while moving). Forward
        kinematics plus camera/light poses is all that observations, success checks and
        the controller read (~6 us, vs ~60 us for a full mj_forward); the next mj_step
        recomputes everything else from the state, so physics is unchanged."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def check_success(self) -> bool:
        s, d = self.spec, self.data
        obj = next(o for o in OBJECTS if o.name == s.obj)
        pos = d.xpos[self._bodies[s.obj]]
        if s.family == "reach":
            return reach_success(d.site_xpos[self._tcp], pos, obj)
        tgt = next(o for o in OBJECTS if o.name == s.target)
        tpos = d.xpos[self._bodies[s.target]]
        if s.family == "push":
            return push_success(pos, tpos, tgt)
        rot = d.xmat[self._bodies[s.target]].reshape(3, 3)
        return place_success(pos, obj, tpos, rot, tgt)

    # -- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Flat float64: [steps, MuJoCo integration state, controller state]."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        phys = np.empty(size)
        mujoco.mj_getState(self.model, self.data, phys, self._state_spec)
        return np.concatenate([[self.steps], phys, self.controller.state()])

    def set_state(self, state: np.ndarray) -> None:
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        state = np.asarray(state, dtype=np.float64)
        want = 1 + size + IKController.STATE_SIZE
        if state.shape != (want,):
            raise ValueError(f"state must have shape ({want},) for this env, got {state.shape}")
        self.steps = int(state[0])
        mujoco.mj_setState(self.model, self.data, state[1 : 1 + size], self._state_spec)
        self.controller.set_state(state[1 + size :])
        mujoco.mj_forward(self.model, self.data)
        self._version += 1

    # -- observations -------------------------------------------------------------------
    def observe(self) -> dict[str, np.ndarray]:
        """The observation dict of the current state (what reset/step return)."""
        return self._obs()

    def _obs(self) -> Mapping[str, np.ndarray]:
        """A dict, or with ``lazy_images`` a LazyObs (the same keys, images on read)."""
        size = self.cfg.image_size
        images: dict[str, Callable[[], np.ndarray]] = {}
        if self.cfg.obs_mode == "rgb":
            images["image"] = functools.partial(
                self._views.render, self.data, self._psi.camera, size
            )
        if self.cfg.wrist_camera:
            images["wrist_image"] = functools.partial(
                self._views.render_named, self.data, "wrist", size
            )
        cheap: dict[str, np.ndarray] = {}
        if self.cfg.obs_mode != "rgb":
            cheap["keypoints"] = self.keypoints(self._psi.camera)
        cheap["proprio"] = self.proprio()
        if self.cfg.lazy_images and images:
            return LazyObs(cheap, images, lambda: self._version)
        return {**{k: render() for k, render in images.items()}, **cheap}

    def keypoint_world(self) -> np.ndarray:
        """[K, 3] world points behind the keypoints: true TCP, then OBJECT_NAMES."""
        d = self.data
        pts = [d.site_xpos[self._tcp]] + [d.xpos[self._bodies[n]] for n in OBJECT_NAMES]
        return np.array(pts)

    def keypoints(self, camera: CameraConfig) -> np.ndarray:
        return project(camera, self.keypoint_world()).astype(np.float32)

    def proprio(self) -> np.ndarray:
        d = self.data
        pos = d.site_xpos[self._tcp_nominal] - BASE_POS
        rpy = rpy_from_rot(d.site_xmat[self._tcp_nominal].reshape(3, 3))
        gap = sum(d.qpos[a] for a in self._finger_adr) - 2 * FINGER_PAD
        return np.concatenate([pos, rpy, [gap, self.controller.gripper]]).astype(np.float32)

    def render_views(
        self, cameras: Sequence[CameraConfig | SystemConfig], mode: str = "rgb"
    ) -> np.ndarray:
        """All cameras of a rig for the current state: [V, H, W, 3] uint8 (``rgb``) or
        [V, K, 2] float32 (``keypoints``)."""
        cams = [c.camera if isinstance(c, SystemConfig) else c for c in cameras]
        for c in cameras:
            if isinstance(c, SystemConfig) and c.morphology != self._psi.morphology:
                raise ValueError(
                    "render_views moves cameras only; a SystemConfig with another morphology "
                    f"({c.morphology}) needs its own env (this one has {self._psi.morphology})"
                )
        if mode == "rgb":
            size = self.cfg.image_size
            return np.stack([self._views.render(self.data, c, size) for c in cams])
        if mode == "keypoints":
            world = self.keypoint_world()
            return np.stack([project(c, world) for c in cams]).astype(np.float32)
        raise ValueError(f"unknown render mode {mode!r}; valid: rgb, keypoints")

    # -- poses (base frame) -------------------------------------------------------------------
    def workspace_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = _workspace(self._psi.morphology.link_scale, self.cfg.controller.max_tilt)
        return lo.copy(), hi.copy()

    def ee_pose(self) -> np.ndarray:
        """Nominal TCP pose [7] (what the robot's own kinematics report)."""
        d = self.data
        rot = d.site_xmat[self._tcp_nominal].reshape(3, 3)
        return np.concatenate([d.site_xpos[self._tcp_nominal] - BASE_POS, quat_from_rot(rot)])

    def home_quat(self) -> np.ndarray:
        """[4] wxyz, base frame: the home orientation (gripper pointing down), what probe
        orientations are relative to (``icwm.envs.probing``)."""
        return quat_from_rot(_DOWN)

    def tcp_pos(self) -> np.ndarray:
        """True TCP position [3] in the base frame (privileged: includes the spacer)."""
        return self.data.site_xpos[self._tcp] - BASE_POS

    def object_poses(self) -> dict[str, np.ndarray]:
        d = self.data
        ids = self._pose_ids
        return {n: np.concatenate([d.xpos[i] - BASE_POS, d.xquat[i]]) for n, i in ids.items()}

    def close(self) -> None:
        self._views.close()


def validate_action(action: Any) -> np.ndarray:
    """[7] float in [-1, 1] (values outside are clipped); wrong shape or NaN raise."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (7,):
        raise ValueError(
            f"action must have shape (7,) = (dx, dy, dz, droll, dpitch, dyaw, gripper), "
            f"got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def make_tabletop(**kwargs: Any) -> TabletopEnv:
    """``make_env("tabletop", task=..., ...)``: kwargs are TabletopConfig fields."""
    return TabletopEnv(TabletopConfig(**kwargs))
