"""Tabletop tasks: three families of graded difficulty over one shared scene.

- ``reach``:      move the gripper above the {color} {object}
- ``push``:       push the {color} block onto the {color} zone
- ``pick_place``: put the {object} in/on the {receptacle}

Every task uses the same scene objects (``scene.OBJECTS``), so keypoints have one layout
for all suites. A layout (where everything stands, the robot's start pose) is drawn from
a seed; ``init_states(task)`` is the task's fixed list of 50 evaluation seeds (the
analogue of LIBERO's fixed initial states).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import numpy as np

from icwm.envs.scene import BASE_POS, FREE_OBJECTS, OBJECTS, ObjectSpec
from icwm.errors import UserError

FAMILIES = ("reach", "push", "pick_place")
MAX_STEPS = {"reach": 80, "push": 220, "pick_place": 200}
N_INIT_STATES = 50
# Where layouts put object centres (world xy, metres): a box around the workspace centre,
# cut to 0.2-0.46 m from the robot base so that even the 70 % arm reaches everything.
LAYOUT_LO, LAYOUT_HI = np.array([-0.14, -0.26]), np.array([0.14, 0.26])
LAYOUT_RADIUS = (0.2, 0.46)
HOME_TCP = np.array([-0.02, 0.0, 0.18])  # start TCP (world), jittered per layout
# "disc" layouts: objects uniform in a disc around the camera orbit's centre (the lookat,
# world origin), with the home TCP above that centre. The default box is longer
# in y than in x and cut by the distance to the base, so the projected layout alone tells
# the camera azimuth (an MLP on one frame's object keypoints: 57 % over 8 views, chance 12 %);
# in a disc the layout's distribution is the same from every azimuth.
# Blocks and cylinders (what reach / push / pick act on) within 0.14 m, the larger static
# objects within 0.24 m (reach never needs to reach them).
DISC_RADIUS = {"free": 0.14, "static": 0.24}
DISC_CENTRE = np.array([0.0, 0.0])  # = CameraConfig.lookat: every azimuth sees the same disc
LayoutName = Literal["box", "disc"]  # object placement regions (TabletopConfig.layout)
LAYOUTS: tuple[str, ...] = get_args(LayoutName)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    family: str  # one of FAMILIES
    instruction: str
    obj: str  # the object the task is about
    target: str | None = None  # zone (push) or receptacle (pick_place)

    @property
    def max_steps(self) -> int:
        return MAX_STEPS[self.family]


def _spec(name: str) -> ObjectSpec:
    return next(o for o in OBJECTS if o.name == name)


def _noun(name: str) -> str:
    o = _spec(name)
    return f"{o.color} {o.kind}"


def _build() -> dict[str, TaskSpec]:
    tasks: list[TaskSpec] = []
    for o in FREE_OBJECTS:
        instruction = f"move the gripper above the {_noun(o.name)}"
        tasks.append(TaskSpec(f"reach_{o.name}", "reach", instruction, o.name))
    for obj, zone in (
        ("red_block", "purple_zone"),
        ("green_block", "orange_zone"),
        ("red_block", "orange_zone"),
    ):
        tasks.append(
            TaskSpec(
                f"push_{obj}_to_{zone}",
                "push",
                f"push the {_noun(obj)} onto the {_noun(zone)}",
                obj,
                zone,
            )
        )
    for obj, rec in (
        ("red_block", "plate"),
        ("green_block", "bin"),
        ("blue_cylinder", "plate"),
        ("yellow_cylinder", "bin"),
    ):
        prep = "on" if rec == "plate" else "in"
        tasks.append(
            TaskSpec(
                f"put_{obj}_{prep}_{rec}",
                "pick_place",
                f"put the {_noun(obj)} {prep} the {rec}",
                obj,
                rec,
            )
        )
    return {t.name: t for t in tasks}


TASKS: dict[str, TaskSpec] = _build()
SUITES: dict[str, tuple[str, ...]] = {
    **{f: tuple(n for n, t in TASKS.items() if t.family == f) for f in FAMILIES},
    "all": tuple(TASKS),
}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise UserError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]


def resolve_tasks(spec: str) -> tuple[str, ...]:
    """A suite name (``reach``, ``push``, ``pick_place``, ``all``), a task name, or a
    comma-separated list of either."""
    out: list[str] = []
    for tok in (t.strip() for t in spec.split(",")):
        if not tok:
            continue
        if tok in SUITES:
            out += SUITES[tok]
        elif tok in TASKS:
            out.append(tok)
        else:
            raise UserError(
                f"unknown task or suite {tok!r}; suites: {', '.join(SUITES)}; "
                f"tasks: {', '.join(TASKS)}"
            )
    if not out:
        raise UserError(f"empty task spec {spec!r}; suites: {', '.join(SUITES)}")
    return tuple(dict.fromkeys(out))


def init_states(task: str) -> list[int]:
    """The task's 50 fixed evaluation seeds (disjoint from small training seeds)."""
    idx = list(TASKS).index(get_task(task).name)
    return [1_000_000 + 1000 * idx + i for i in range(N_INIT_STATES)]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where everything starts: xy [2] and yaw per object, the start TCP (world)."""

    xy: dict[str, np.ndarray]
    yaw: dict[str, float]
    home_tcp: np.ndarray


def _candidates(shape: str, rng: np.random.Generator, margin: float, radius: float) -> np.ndarray:
    """64 candidate object centres [64, 2] (world xy) for ``shape`` ("box" or "disc")."""
    if shape == "box":
        c = rng.uniform(LAYOUT_LO + margin, LAYOUT_HI - margin, (64, 2))
        r_base = np.linalg.norm(c - BASE_POS[:2], axis=1)
        good = (r_base >= LAYOUT_RADIUS[0]) & (r_base <= LAYOUT_RADIUS[1])
        return np.where(good[:, None], c, np.nan)
    r = (radius - margin) * np.sqrt(rng.uniform(0, 1, 64))
    theta = rng.uniform(-np.pi, np.pi, 64)
    return DISC_CENTRE + np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)


def disc_offset(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A uniform point [2] of the disc of ``radius`` around 0 (a square would favour the
    diagonals and so tell directions apart)."""
    r, theta = radius * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(theta), r * np.sin(theta)])


def sample_layout(
    task: TaskSpec, rng: np.random.Generator, n_distractors: int = 0, shape: str = "box"
) -> Layout:
    """Non-overlapping positions for all objects (rejection sampling) in the ``shape``
    region (``LAYOUTS``). Push tasks keep the block at least 12 cm from its zone so there
    is something to push."""
    if shape not in LAYOUTS:
        raise UserError(f"unknown layout {shape!r}; valid: {', '.join(LAYOUTS)}")
    clearance = 0.02
    for _ in range(200):
        placed: list[tuple[np.ndarray, float]] = []
        xy: dict[str, np.ndarray] = {}
        ok = True
        for o in OBJECTS:
            # 64 candidates at once; keep the first that is reachable and free.
            radius = DISC_RADIUS["free" if o.kind in ("block", "cylinder") else "static"]
            c = _candidates(shape, rng, o.footprint * 0.6, radius)
            good = ~np.isnan(c[:, 0])
            for q, r in placed:
                good &= np.linalg.norm(c - q, axis=1) > r + o.footprint + clearance
            if not good.any():
                ok = False
                break
            p = c[np.argmax(good)]
            placed.append((p, o.footprint))
            xy[o.name] = p
        if ok and task.family == "push":
            ok = _push_path_clear(task, xy)
        if ok:
            break
    else:  # pragma: no cover - the box is large enough that this does not happen
        raise RuntimeError("could not sample a layout")
    for i in range(n_distractors):  # small extras wherever they fit (best effort)
        c = rng.uniform(LAYOUT_LO - 0.04, LAYOUT_HI + 0.04, (64, 2))
        good = np.ones(len(c), dtype=bool)
        for q, r in placed:
            good &= np.linalg.norm(c - q, axis=1) > r + 0.03
        p = c[np.argmax(good)]
        placed.append((p, 0.02))
        xy[f"distractor{i}"] = p
    yaw = {name: float(rng.uniform(-np.pi, np.pi)) for name in xy}
    for o in OBJECTS:
        if o.kind in ("bin", "zone", "plate"):
            yaw[o.name] = float(rng.uniform(-0.4, 0.4))
    if shape == "disc":
        home = np.array([*DISC_CENTRE, HOME_TCP[2]])
        home += np.array([*disc_offset(rng, 0.03), rng.uniform(-0.02, 0.02)])
    else:
        home = HOME_TCP + np.concatenate([rng.uniform(-0.03, 0.03, 2), rng.uniform(-0.02, 0.02, 1)])
    return Layout(xy=xy, yaw=yaw, home_tcp=home)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    t = np.clip((p - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _push_path_clear(task: TaskSpec, xy: dict[str, np.ndarray]) -> bool:
    """At least 12 cm to push, and nothing else in the corridor the object and the
    gripper sweep (from behind the object to the zone centre)."""
    start, end = xy[task.obj], xy[task.target]
    if np.linalg.norm(end - start) < 0.12:
        return False
    d = (end - start) / np.linalg.norm(end - start)
    obj = next(o for o in OBJECTS if o.name == task.obj)
    behind = start - d * (obj.footprint + 0.05)
    for o in OBJECTS:
        if o.name in (task.obj, task.target) or o.kind == "zone":
            continue
        if _segment_distance(xy[o.name], behind, end) < o.footprint + obj.footprint + 0.02:
            return False
    return True


# -- success -------------------------------------------------------------------------
def reach_success(tcp: np.ndarray, obj_pos: np.ndarray, obj: ObjectSpec) -> bool:
    """TCP within 3 cm of the object's axis and 2-12 cm above its top."""
    above = tcp[2] - (obj_pos[2] + obj.half_height)
    return bool(np.linalg.norm(tcp[:2] - obj_pos[:2]) < 0.03 and 0.02 <= above <= 0.12)


def push_success(obj_pos: np.ndarray, zone_pos: np.ndarray, zone: ObjectSpec) -> bool:
    """The object's centre inside the zone and still on the table."""
    return bool(np.linalg.norm(obj_pos[:2] - zone_pos[:2]) < zone.half_size and obj_pos[2] < 0.05)


def place_success(
    obj_pos: np.ndarray, obj: ObjectSpec, rec_pos: np.ndarray, rec_rot: np.ndarray, rec: ObjectSpec
) -> bool:
    """The object's centre over the receptacle (inside its rim) and resting on it."""
    local = rec_rot.T @ (obj_pos - rec_pos)
    inner = rec.half_size - 0.01
    if rec.kind == "plate":
        inside = np.hypot(*local[:2]) < inner
    else:
        inside = np.all(np.abs(local[:2]) < inner)
    floor = rec.half_height * 2 if rec.kind == "plate" else 0.01  # support surface height
    resting = abs(obj_pos[2] - obj.half_height - floor) < 0.015
    return bool(inside and resting)
