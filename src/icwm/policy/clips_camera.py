"""ClipsCamera: the camera a probe pool's geometry gives (``ray_source="clips_geometry"``).

A TCP detector finds the tool in each pool clip's first and last frame once, when the pool
is installed; each step then reads the orbit camera that explains those image motions
under the clips' commanded moves (``icwm.models.clip_geometry.orbit_view_from_clips``),
from the step's drawn clips or the whole pool, as the row ``RayEstimator.forward`` takes
in place of parts of its estimate. ``ModelPolicy`` holds one per policy.
"""

from __future__ import annotations

import math

import torch

from icwm.errors import UserError
from icwm.models.clip_geometry import TcpDetector, orbit_view_from_clips
from icwm.models.ray_estimate import NOMINAL_FOVY_DEG
from icwm.policy.base import GeometryClips, GeometryReads


class ClipsCamera:
    """(detector, what to read, from which clips, the outlier factor) -> per-pool readings.
    The choices are ``ModelPolicy``'s, checked there."""

    def __init__(
        self,
        detector: TcpDetector,
        reads: GeometryReads = "azimuth",
        clips: GeometryClips = "drawn",
        outliers: float = 0.0,
    ) -> None:
        if reads == "camera" and detector.distance_calibration is None:
            raise UserError(
                "geometry_reads='camera' reads the distance through the detector's distance "
                "calibration, and this detector has none: train it again with `icwm train "
                "tcp-detector` (or read 'azimuth' / 'view')"
            )
        self.detector, self.reads, self.clips = detector, reads, clips
        self.outliers = float(outliers)
        # per pool clip: TCP start [M, 2], its motion [M, 2], the commanded move [M, 3]
        self.tcp: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._pool_row: torch.Tensor | None = None  # clips "pool": the same every step

    def set_pool(self, batch: dict[str, torch.Tensor] | None) -> None:
        """The pool's ``context_start`` / ``context_end`` [1, M, ...] and
        ``context_actions`` [1, M, k, 7] (None: no pool, or none to read)."""
        self.tcp, self._pool_row = None, None
        if batch is None:
            return
        start = self.detector.points(batch["context_start"][0])
        end = self.detector.points(batch["context_end"][0])
        moves = batch["context_actions"][0, :, :, :3].sum(1)  # [M, 3] commanded
        self.tcp = (start, end - start, moves)

    def row(self, index: torch.Tensor | None) -> torch.Tensor:
        """[1, 4]: what the clips ``index`` [N] of the pool (or the whole pool, with clips
        "pool") give by their TCP motion: azimuth, elevation (radians), and the distance's
        reach and offset. NaN where ``reads`` leaves the estimate its own, and everywhere
        without a pool or without drawn clips."""
        if self.tcp is None or index is None or len(index) == 0:
            return torch.full((1, 4), math.nan)
        if self.clips == "drawn":
            return self._read(index)
        if self._pool_row is None:
            self._pool_row = self._read(torch.arange(len(self.tcp[0])))
        return self._pool_row.clone()

    def _read(self, index: torch.Tensor) -> torch.Tensor:
        """``row`` from the pool clips ``index`` [N]."""
        out = torch.full((1, 4), math.nan)
        start, motion, moves = (t[index][None] for t in self.tcp)
        valid = torch.ones(1, len(index), dtype=torch.bool)
        # the fov enters only the perspective correction: the nominal one, the estimate's prior
        fovy = torch.full((1,), math.radians(NOMINAL_FOVY_DEG))
        view = orbit_view_from_clips(start, motion, moves, valid, fovy, self.outliers)
        out[:, 0] = view.azimuth
        if self.reads in ("view", "camera"):
            out[:, 1] = view.elevation
        if self.reads == "camera":
            reach, offset = self.detector.distance_calibration.terms(view)
            out[:, 2], out[:, 3] = reach, offset
        return out
