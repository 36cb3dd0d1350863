"""The policy interface every evaluator, server and client talks to.

``Policy`` is the one contract: a subclass implements ``predict_action`` and ``metadata``;
every other hook has a default that does nothing, so the harness (``icwm.eval.rollout``)
and the server (``icwm.serve.session``) call each hook on every policy, never asking
whether it exists. The order of calls in one evaluation episode:

    policy.reset(); policy.reseed(rng); policy.bind(env); policy.set_system(psi)
    pool = policy.probe(env, ...) if policy.uses_context else None
    policy.set_context(pool)
    chunk = policy.predict_action(obs, instruction)   # [T, 7], repeated until done

A server session calls ``fork()`` once (its own copy), ``set_system`` and ``set_context``
when the robot's probe pool arrives, ``reset`` per episode and ``predict_action`` per call.
Torch-free, so the echo test server needs no torch.
"""

from __future__ import annotations

import abc
import copy
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np

from icwm.types import ClipPool

if TYPE_CHECKING:
    from icwm.envs.probe_targets import ProbeStrategy
    from icwm.envs.psi import SystemConfig

# How a context policy draws its N clips from the probe pool: every step (the paper's) or
# once per episode.
ContextSampling = Literal["per_step", "per_episode"]
# How no_actions / no_images are applied: left out of the model's sequence ("omit", the
# paper's, where the model can: model.omitted_ablations) or zeroed ("zero"); "auto" omits
# where the model can and zeroes otherwise. no_context always removes the clips (N = 0).
AblationMode = Literal["auto", "omit", "zero"]
# Where a ray_estimate model's per-keypoint rays come from at test time: its own estimate
# (the policy), the same with parts of the camera its clips' geometry gives
# (clips_geometry: icwm only, with a TCP detector; icwm.models.clip_geometry), or the true
# camera's (a diagnostic: the success a perfect estimate buys).
RaySource = Literal["estimate", "clips_geometry", "truth"]
# What clips_geometry reads off the clips in place of the estimate's: the azimuth; the
# azimuth and elevation ("view"); or those and the distance ("camera": the detector's
# distance calibration). The fov stays the estimate's.
GeometryReads = Literal["azimuth", "view", "camera"]
# Which clips it reads: the step's N drawn clips, or the episode's whole probe pool.
GeometryClips = Literal["drawn", "pool"]
CONTEXT_SAMPLINGS: tuple[str, ...] = get_args(ContextSampling)
ABLATION_MODES: tuple[str, ...] = get_args(AblationMode)
RAY_SOURCES: tuple[str, ...] = get_args(RaySource)
GEOMETRY_READS: tuple[str, ...] = get_args(GeometryReads)
GEOMETRY_CLIPS: tuple[str, ...] = get_args(GeometryClips)
# (geometry_reads, geometry_clips) when nothing says otherwise: ModelPolicy's defaults, and
# what eval, serve and the pipeline accept without clips_geometry
DEFAULT_GEOMETRY: tuple[str, str] = ("azimuth", "drawn")


class Policy(abc.ABC):
    """A closed-loop policy. ``predict_action`` returns an action chunk ``[T, 7]``.

    ``decode_failures`` counts action chunks whose ids decoded to the wrong length (a
    policy that decodes no tokens leaves it at 0); the harness reports its growth per
    episode.
    """

    decode_failures: int = 0

    # ---- what a subclass must provide ------------------------------------------------
    @abc.abstractmethod
    def predict_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """obs: the env's observation dict ("image" [H, W, 3] uint8 or "keypoints" [K, 2],
        "proprio" [P]) -> actions [T, 7] in [-1, 1]."""

    @abc.abstractmethod
    def metadata(self) -> dict[str, Any]:
        """What a server announces: variant, context size, obs mode and shape, chunk size."""

    # ---- optional hooks (defaults: nothing to do) --------------------------------------
    @property
    def uses_context(self) -> bool:
        """Whether the policy wants a probe pool (the harness probes only then; such a
        policy also implements ``probe``)."""
        return False

    def reset(self) -> None:  # noqa: B027 (optional hook)
        """Forget per-episode state (held context samples, caches)."""

    def set_context(self, pool: ClipPool | None) -> None:  # noqa: B027 (optional hook)
        """Install the probe pool of the current configuration (None: no context)."""

    def reseed(self, rng: np.random.Generator) -> None:  # noqa: B027 (optional hook)
        """Take the episode's randomness (context sampling) from ``rng``."""

    def bind(self, env: Any) -> None:  # noqa: B027 (optional hook)
        """Attach the episode's env (a privileged policy, e.g. the scripted expert, reads
        its true state). Called after ``reset``, before the env is reset."""

    def set_system(self, psi: SystemConfig) -> None:  # noqa: B027 (optional hook)
        """The true configuration psi; only oracle baselines (EXP, EXP-ray) read it."""

    def fork(self) -> Policy:
        """A copy for another server session: by default a shallow copy (shared weights,
        own attributes, so ``set_context`` on one copy does not touch the others)."""
        return copy.copy(self)

    def probe(
        self, env: Any, n_probes: int = 20, strategy: ProbeStrategy = "random",
        rng: np.random.Generator | None = None, restore: bool = True,
    ) -> ClipPool:  # fmt: skip
        """Record the probe pool under env's current psi (policies whose ``uses_context``
        is True implement it)."""
        raise NotImplementedError(
            f"{type(self).__name__} uses context but does not implement probe(env, ...)"
        )
