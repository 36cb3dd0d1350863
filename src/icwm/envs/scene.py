"""MJCF for the tabletop: a 6-DoF arm of simple shapes, a two-finger gripper, a table and
the task objects.

World frame: the table top is the plane z = 0 and the workspace centre is the world
origin (the default camera ``lookat``). The robot base stands at ``BASE_POS`` on the -x
side of the workspace, unrotated, so the base frame is the world frame shifted by
``BASE_POS``. Every scene holds the same task objects (``OBJECTS``: four graspable ones,
two receptacles, two coloured zones) so that all tasks share one keypoint layout.

The arm (zero configuration points straight up): j1 yaw (z) at the base, j2 shoulder
pitch (y), j3 elbow pitch (y), j4 wrist pitch (y), j5 wrist roll (x), j6 tool yaw (z),
then the flange. ``Morphology.link_scale`` scales both arm links and the wrist link (the
column is the mounting and keeps its height); the gripper keeps its size.
``Morphology.spacer_m`` inserts a rigid cylinder between flange and gripper; the
controller's site ``tcp_nominal`` sits where the TCP would be without the spacer,
the site ``tcp`` is where it really is.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from icwm.envs.psi import Morphology
from icwm.errors import UserError

BASE_POS = np.array([-0.30, 0.0, 0.0])
# The column is the mounting (not scaled); the two arm links and the wrist link scale.
COLUMN_H, UPPER_L, FORE_L, WRIST_L = 0.10, 0.28, 0.44, 0.06
# Gripper geometry along the tool axis (flange frame, metres).
HAND_H = 0.03  # palm thickness
FINGER_L = 0.06  # finger length below the palm
TCP_OFFSET = HAND_H + FINGER_L - 0.015  # TCP 1.5 cm above the fingertips
FINGER_OPEN, FINGER_CLOSED = 0.045, 0.006  # slide-joint range: half-gap + pad thickness
FINGER_PAD = 0.006  # half thickness of a finger along the closing axis


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One task object. ``kind``: block/cylinder (free bodies), plate/bin (static
    receptacles on mocap bodies) or zone (a flat coloured patch, visual only)."""

    name: str
    color: str
    kind: str
    half_size: float  # xy radius (cylinder/plate/zone) or half edge (block/bin)
    half_height: float

    @property
    def noun(self) -> str:
        return {"plate": "plate", "bin": "bin", "zone": "zone"}.get(self.kind, self.kind)

    @property
    def footprint(self) -> float:
        """Radius of a disc that covers the object in xy (for layout and probing)."""
        return self.half_size * (np.sqrt(2.0) if self.kind in ("block", "bin") else 1.0)


RGBA = {
    "red": (0.85, 0.15, 0.12, 1),
    "green": (0.15, 0.7, 0.2, 1),
    "blue": (0.15, 0.3, 0.85, 1),
    "yellow": (0.95, 0.8, 0.1, 1),
    "white": (0.92, 0.92, 0.9, 1),
    "brown": (0.5, 0.33, 0.2, 1),
    "purple": (0.55, 0.2, 0.7, 1),
    "orange": (0.95, 0.5, 0.1, 1),
}
OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("red_block", "red", "block", 0.0225, 0.0225),
    ObjectSpec("green_block", "green", "block", 0.0225, 0.0225),
    ObjectSpec("blue_cylinder", "blue", "cylinder", 0.022, 0.03),
    ObjectSpec("yellow_cylinder", "yellow", "cylinder", 0.022, 0.03),
    ObjectSpec("plate", "white", "plate", 0.06, 0.006),
    ObjectSpec("bin", "brown", "bin", 0.055, 0.025),
    ObjectSpec("purple_zone", "purple", "zone", 0.045, 0.0005),
    ObjectSpec("orange_zone", "orange", "zone", 0.045, 0.0005),
)
OBJECT_NAMES = tuple(o.name for o in OBJECTS)
FREE_OBJECTS = tuple(o for o in OBJECTS if o.kind in ("block", "cylinder"))
STATIC_OBJECTS = tuple(o for o in OBJECTS if o.kind not in ("block", "cylinder"))
# Named table looks: the first three are the training tables, the rest are unseen.
TABLE_TEXTURES: dict[str, str] = {
    "default": '<texture name="table" type="2d" builtin="flat" rgb1=".62 .5 .38" '
    'width="8" height="8"/>',
    "light": '<texture name="table" type="2d" builtin="flat" rgb1=".78 .74 .66" '
    'width="8" height="8"/>',
    "checker": '<texture name="table" type="2d" builtin="checker" rgb1=".6 .5 .4" '
    'rgb2=".5 .42 .33" width="64" height="64"/>',
    "unseen_dark": '<texture name="table" type="2d" builtin="flat" rgb1=".25 .22 .2" '
    'width="8" height="8"/>',
    "unseen_blue_checker": '<texture name="table" type="2d" builtin="checker" '
    'rgb1=".35 .45 .6" rgb2=".6 .7 .8" width="64" height="64"/>',
    "unseen_gradient": '<texture name="table" type="2d" builtin="gradient" '
    'rgb1=".8 .6 .6" rgb2=".3 .5 .3" width="64" height="64"/>',
}
DISTRACTOR_COLORS = ("white", "brown", "purple", "orange", "red", "green", "blue", "yellow")
MAX_DISTRACTORS = 12


def _f(*xs: float) -> str:
    return " ".join(f"{x:.5g}" for x in xs)


def _robot_xml(m: Morphology) -> str:
    s = m.link_scale
    col, up, fore, wr = COLUMN_H, UPPER_L * s, FORE_L * s, WRIST_L * s
    sp = m.spacer_m
    spacer = (
        f'<geom class="visual" type="cylinder" size="0.022 {sp / 2:.5g}" pos="0 0 {sp / 2:.5g}"'
        ' rgba=".9 .45 .1 1"/>'
        if sp > 0
        else ""
    )
    size = _f(0.012, FINGER_PAD, FINGER_L / 2 + 0.004)
    zc = HAND_H + FINGER_L / 2 - 0.004
    finger = f'<geom class="finger" type="box" size="{size}" pos="0 0 {zc:.5g}"/>'
    xml = f"""
    <body name="base" pos="{_f(*BASE_POS)}">
      <geom class="visual" type="cylinder" size="0.09 0.02" pos="0 0 0.02" rgba=".25 .25 .28 1"/>
      <body name="link1">
        <joint name="j1" axis="0 0 1" range="-2.9 2.9"/>
        <geom class="link" type="cylinder" size="0.055 {col / 2:.5g}" pos="0 0 {col / 2:.5g}"/>
        <body name="link2" pos="0 0 {col:.5g}">
          <joint name="j2" axis="0 1 0" range="-1.2 1.7"/>
          <geom class="joint" type="cylinder" size="0.055 0.06" zaxis="0 1 0"/>
          <geom class="link" type="capsule" size="0.04" fromto="0 0 0 0 0 {up:.5g}"/>
          <body name="link3" pos="0 0 {up:.5g}">
            <joint name="j3" axis="0 1 0" range="0 2.9"/>
            <geom class="joint" type="cylinder" size="0.045 0.05" zaxis="0 1 0"/>
            <geom class="link" type="capsule" size="0.033" fromto="0 0 0 0 0 {fore:.5g}"/>
            <body name="link4" pos="0 0 {fore:.5g}">
              <joint name="j4" axis="0 1 0" range="-1.0 3.0"/>
              <geom class="joint" type="cylinder" size="0.035 0.04" zaxis="0 1 0"/>
              <geom class="link" type="cylinder" size="0.028 {wr / 2:.5g}" pos="0 0 {wr / 2:.5g}"/>
              <body name="link5" pos="0 0 {wr:.5g}">
                <joint name="j5" axis="1 0 0" range="-1.6 1.6"/>
                <geom class="joint" type="sphere" size="0.032"/>
                <body name="flange">
                  <joint name="j6" axis="0 0 1" range="-2.9 2.9"/>
                  <geom class="visual" type="cylinder" size="0.03 0.006" pos="0 0 0.006"/>
                  <site name="tcp_nominal" pos="0 0 {TCP_OFFSET:.5g}" quat="0 0 1 0"/>
                  {spacer}
                  <body name="gripper" pos="0 0 {sp:.5g}">
                    <geom class="hand" type="box" size="0.022 0.06 {HAND_H / 2:.5g}"
                          pos="0 0 {HAND_H / 2:.5g}"/>
                    <site name="tcp" pos="0 0 {TCP_OFFSET:.5g}" quat="0 0 1 0"/>
                    <camera name="wrist" pos="0.06 0 -0.01" xyaxes="0 1 0 0.9 0 0.4"
                            fovy="70"/>
                    <body name="finger_l" pos="0 0 0">
                      <joint name="finger_l" type="slide" axis="0 1 0"
                             range="{FINGER_CLOSED} {FINGER_OPEN}"/>
                      {finger}
                    </body>
                    <body name="finger_r" pos="0 0 0">
                      <joint name="finger_r" type="slide" axis="0 -1 0"
                             range="{FINGER_CLOSED} {FINGER_OPEN}"/>
                      {finger}
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""
    # Gravity compensation on every moving robot body: the position servos then only
    # fight inertia, so tracking does not sag with the load.
    return (
        xml.replace('<body name="link', '<body gravcomp="1" name="link')
        .replace('<body name="f', '<body gravcomp="1" name="f')
        .replace('<body name="gripper"', '<body gravcomp="1" name="gripper"')
    )


def _object_xml(o: ObjectSpec) -> str:
    rgba = _f(*RGBA[o.color])
    hs, hh = o.half_size, o.half_height
    if o.kind == "block":
        geom = f'<geom class="object" type="box" size="{_f(hs, hs, hh)}" rgba="{rgba}"/>'
    elif o.kind == "cylinder":
        geom = f'<geom class="object" type="cylinder" size="{_f(hs, hh)}" rgba="{rgba}"/>'
    elif o.kind == "plate":
        geom = f'<geom class="static" type="cylinder" size="{_f(hs, hh)}" rgba="{rgba}"/>'
    elif o.kind == "bin":
        t = 0.005  # wall half thickness
        walls = [
            f'<geom class="static" type="box" size="{_f(hs, hs, t)}" pos="0 0 {-hh + t:.5g}"/>'
        ]
        for x, y, sx, sy in ((hs - t, 0, t, hs), (-hs + t, 0, t, hs), (0, hs - t, hs, t),
                             (0, -hs + t, hs, t)):  # fmt: skip
            walls.append(
                f'<geom class="static" type="box" size="{_f(sx, sy, hh)}" pos="{_f(x, y, 0)}"/>'
            )
        geom = "\n".join(w.replace("/>", f' rgba="{rgba}"/>') for w in walls)
    else:  # zone: a visual patch on the table
        geom = f'<geom class="visual" type="cylinder" size="{_f(hs, hh)}" rgba="{rgba}"/>'
    if o.kind in ("block", "cylinder"):
        return f'<body name="{o.name}" pos="0 0 {hh}"><freejoint name="{o.name}"/>{geom}</body>'
    return f'<body name="{o.name}" mocap="true" pos="0 0 {hh}">{geom}</body>'


def _distractor_xml(i: int) -> str:
    rgba = _f(*RGBA[DISTRACTOR_COLORS[i % len(DISTRACTOR_COLORS)]])
    kind = ("box", "cylinder", "sphere")[i % 3]
    size = {"box": "0.015 0.015 0.015", "cylinder": "0.015 0.015", "sphere": "0.015"}[kind]
    return (
        f'<body name="distractor{i}" pos="0 0 0.015"><freejoint name="distractor{i}"/>'
        f'<geom class="object" type="{kind}" size="{size}" rgba="{rgba}"/></body>'
    )


def scene_xml(
    morphology: Morphology | None = None, distractors: int = 0, table_texture: str = "default"
) -> str:
    """The whole scene as an MJCF string (shadows off, simple geoms: fast on a CPU)."""
    morphology = morphology or Morphology()
    if table_texture not in TABLE_TEXTURES:
        raise UserError(
            f"unknown table_texture {table_texture!r}; valid: {', '.join(TABLE_TEXTURES)}"
        )
    if not 0 <= distractors <= MAX_DISTRACTORS:
        raise UserError(f"distractors must be in [0, {MAX_DISTRACTORS}], got {distractors}")
    objects = "\n".join(_object_xml(o) for o in OBJECTS)
    extra = "\n".join(_distractor_xml(i) for i in range(distractors))
    return f"""
<mujoco model="icwm_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="256" offheight="256" fovy="45"/>
    <headlight ambient=".45 .45 .45" diffuse=".45 .45 .45" specular="0 0 0"/>
  </visual>
  <asset>
    {TABLE_TEXTURES[table_texture]}
    <material name="table" texture="table" texrepeat="4 4"/>
    <texture name="floor" type="2d" builtin="flat" rgb1=".3 .32 .35" width="8" height="8"/>
    <material name="floor" texture="floor"/>
  </asset>
  <default>
    <joint damping="2" armature="0.05"/>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="link"><geom contype="0" conaffinity="0" rgba=".82 .82 .85 1" mass="1"/>
    </default>
    <default class="joint"><geom contype="0" conaffinity="0" rgba=".3 .3 .35 1" mass="0.2"/>
    </default>
    <default class="hand"><geom contype="1" conaffinity="1" rgba=".2 .2 .22 1" mass="0.3"
      friction="1 0.01 0.001"/></default>
    <default class="finger"><geom contype="2" conaffinity="1" rgba=".1 .1 .1 1" mass="0.05"
      friction="1.5 0.02 0.002" condim="4"/></default>
    <default class="object"><geom contype="1" conaffinity="3" mass="0.08"
      friction="1 0.01 0.001" condim="4"/></default>
    <default class="static"><geom contype="1" conaffinity="3" friction="0.8 0.01 0.001"/>
    </default>
  </default>
  <worldbody>
    <light directional="true" pos="0.3 0.3 2" dir="-0.2 -0.2 -1" diffuse=".45 .45 .45"
           castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="floor"
          contype="0" conaffinity="0"/>
    <geom name="table_visual" type="box" size="0.65 0.55 0.02" pos="0.05 0 -0.02"
          material="table" contype="0" conaffinity="0"/>
    <!-- The table top collides as a plane: fewer contact points than box-on-box. Its
         priority makes its friction the contact's (MuJoCo otherwise takes the larger of
         the two, the objects' 1.0): at 1.0 a block pushed by a finger spanning its face
         is on the verge of tipping over its front edge (tips when mu > w/h = 1). -->
    <geom name="table" type="plane" size="0.65 0.55 0.01" pos="0.05 0 0" rgba="0 0 0 0"
          contype="1" conaffinity="3" friction="0.5 0.01 0.001" condim="4" priority="1"/>
    {_robot_xml(morphology)}
    {objects}
    {extra}
  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
  </contact>
  <actuator>
    <position name="a1" joint="j1" kp="1500" kv="80" ctrlrange="-2.9 2.9"/>
    <position name="a2" joint="j2" kp="1500" kv="80" ctrlrange="-1.2 1.7"/>
    <position name="a3" joint="j3" kp="1200" kv="60" ctrlrange="0 2.9"/>
    <position name="a4" joint="j4" kp="500" kv="25" ctrlrange="-1.0 3.0"/>
    <position name="a5" joint="j5" kp="300" kv="15" ctrlrange="-1.6 1.6"/>
    <position name="a6" joint="j6" kp="200" kv="10" ctrlrange="-2.9 2.9"/>
    <position name="grip_l" joint="finger_l" kp="600" kv="10" ctrlrange="-0.01 0.045"
              forcerange="-25 25"/>
    <position name="grip_r" joint="finger_r" kp="600" kv="10" ctrlrange="-0.01 0.045"
              forcerange="-25 25"/>
  </actuator>
</mujoco>"""


ROBOT_BODIES = ("link1", "link2", "link3", "link4", "link5", "flange", "gripper")
ARM_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
