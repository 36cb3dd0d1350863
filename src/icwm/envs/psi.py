"""System configurations psi: what ICWM must identify in context.

A psi is a small frozen value (camera on an orbit + morphology) that is serialised into
datasets and result files. Azimuth is measured counter-clockwise about the world z-axis
through the workspace centre, from the world +x axis; elevation is above the table plane.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from typing import Any

from icwm.errors import UserError

# The paper's cross-view protocol (14 azimuths, degrees).
TRAIN_AZIMUTHS: tuple[float, ...] = (30.0, 60.0, 90.0, 120.0, 240.0, 270.0, 300.0, 330.0)
HELDOUT_AZIMUTHS: tuple[float, ...] = (45.0, 135.0, 225.0, 255.0, 285.0, 315.0)
AZIMUTH_SPLITS: dict[str, tuple[float, ...]] = {
    "train": TRAIN_AZIMUTHS,
    "heldout": HELDOUT_AZIMUTHS,
    "all": tuple(sorted(TRAIN_AZIMUTHS + HELDOUT_AZIMUTHS)),
}
# Morphology protocol: link-length scales (train on 1.0 and 0.7, test 0.9 and 0.8) and
# flange spacers (metres) that the controller does not know about.
LINK_SCALE_SPLITS: dict[str, tuple[float, ...]] = {
    "train": (1.0, 0.7),
    "heldout": (0.9, 0.8),
    "all": (1.0, 0.9, 0.8, 0.7),
}
SPACERS_M: tuple[float, ...] = (0.02, 0.04, 0.08)
IMAGE_SIZES = (64, 224)  # smallest and largest rendered image side (pixels)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A camera on an orbit around ``lookat`` (world frame, metres / degrees)."""

    azimuth_deg: float = 90.0
    elevation_deg: float = 35.0
    distance: float = 1.3
    fovy_deg: float = 45.0
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not -90.0 < self.elevation_deg < 90.0:
            raise UserError(f"elevation_deg must be in (-90, 90), got {self.elevation_deg}")
        if self.distance <= 0:
            raise UserError(f"distance must be positive, got {self.distance}")
        if not 1.0 <= self.fovy_deg <= 170.0:
            raise UserError(f"fovy_deg must be in [1, 170], got {self.fovy_deg}")

    def position(self) -> tuple[float, float, float]:
        """Camera centre in the world frame."""
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        cx, cy, cz = self.lookat
        return (
            cx + self.distance * math.cos(el) * math.cos(az),
            cy + self.distance * math.cos(el) * math.sin(az),
            cz + self.distance * math.sin(el),
        )


@dataclasses.dataclass(frozen=True)
class Morphology:
    """Robot morphology: link lengths scaled by ``link_scale``; a rigid ``spacer_m`` on the
    flange moves the gripper outward without the controller being told."""

    link_scale: float = 1.0
    spacer_m: float = 0.0

    def __post_init__(self) -> None:
        if not 0.3 <= self.link_scale <= 1.5:
            raise UserError(f"link_scale must be in [0.3, 1.5], got {self.link_scale}")
        if not 0.0 <= self.spacer_m <= 0.2:
            raise UserError(f"spacer_m must be in [0, 0.2] metres, got {self.spacer_m}")


@dataclasses.dataclass(frozen=True)
class SystemConfig:
    """psi: everything about the system that the policy is not told directly."""

    camera: CameraConfig = CameraConfig()
    morphology: Morphology = Morphology()

    @property
    def key(self) -> str:
        """A stable, human-readable id, used as a group name in datasets and results."""
        c, m = self.camera, self.morphology
        return (
            f"az{c.azimuth_deg:06.2f}_el{c.elevation_deg:05.2f}_d{c.distance:.3f}"
            f"_fov{c.fovy_deg:.1f}_ls{m.link_scale:.3f}_sp{m.spacer_m:.3f}"
        )

    def with_azimuth(self, azimuth_deg: float) -> SystemConfig:
        cam = dataclasses.replace(self.camera, azimuth_deg=float(azimuth_deg) % 360.0)
        return dataclasses.replace(self, camera=cam)

    def rotated(self, delta_deg: float) -> SystemConfig:
        """The same system with the camera moved ``delta_deg`` around the orbit (the
        false-context ablation uses +180)."""
        return self.with_azimuth(self.camera.azimuth_deg + delta_deg)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SystemConfig:
        try:
            cam = dict(d["camera"])
            cam["lookat"] = tuple(cam.get("lookat", (0.0, 0.0, 0.0)))
            return cls(camera=CameraConfig(**cam), morphology=Morphology(**d["morphology"]))
        except (KeyError, TypeError) as e:
            raise UserError(f"not a SystemConfig dict ({e}): {d!r}") from e


def resolve_azimuths(spec: str | Sequence[float]) -> tuple[float, ...]:
    """A split name (``train``, ``heldout``, ``all``) or a comma list like ``"45,135"``;
    every azimuth in [0, 360) degrees (a list is not wrapped: 999 is an error, not 279)."""
    if not isinstance(spec, str):
        values = tuple(float(a) for a in spec)
    else:
        name = spec.strip()
        if name in AZIMUTH_SPLITS:
            return AZIMUTH_SPLITS[name]
        try:
            values = tuple(float(tok) for tok in name.split(",") if tok.strip())
        except ValueError:
            raise UserError(
                f"unknown azimuth split {spec!r}: use one of {sorted(AZIMUTH_SPLITS)} "
                "or a comma-separated list of degrees such as '45,135'"
            ) from None
        if not values:
            raise UserError(f"empty azimuth list {spec!r}; splits: {sorted(AZIMUTH_SPLITS)}")
    bad = [a for a in values if not 0.0 <= a < 360.0]
    if bad:
        raise UserError(
            f"azimuths must be in [0, 360) degrees, got {', '.join(f'{a:g}' for a in bad)} "
            f"in {spec!r}"
        )
    return values


def check_view_fields(
    owner: str, azimuths: str | None, elevation_deg: float | None = None,
    distance: float | None = None, fovy_deg: float | None = None,
    image_size: int | None = None,
) -> None:  # fmt: skip
    """Validate a config's viewpoint fields (None: not set), naming ``owner`` (its class)."""
    if azimuths is not None:
        try:
            resolve_azimuths(azimuths)
        except UserError as e:
            raise UserError(f"{owner}.azimuths: {e}") from None
    cam = CameraConfig()
    for field, value in (("elevation_deg", elevation_deg), ("distance", distance),
                         ("fovy_deg", fovy_deg)):  # fmt: skip
        if value is not None:
            try:
                dataclasses.replace(cam, **{field: value})
            except UserError as e:
                raise UserError(f"{owner}.{e}") from None
    if image_size is not None and not IMAGE_SIZES[0] <= image_size <= IMAGE_SIZES[1]:
        raise UserError(
            f"{owner}.image_size must be in [{IMAGE_SIZES[0]}, {IMAGE_SIZES[1]}] pixels, "
            f"got {image_size}"
        )


def camera_rig(
    azimuths: str | Iterable[float], base: SystemConfig | None = None
) -> list[SystemConfig]:
    """One SystemConfig per azimuth, sharing everything else with ``base``."""
    base = base or SystemConfig()
    spec = azimuths if isinstance(azimuths, str) else tuple(azimuths)
    return [base.with_azimuth(a) for a in resolve_azimuths(spec)]
