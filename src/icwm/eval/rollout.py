"""One closed-loop evaluation episode: reset to a fixed initial state, probe (if the
policy reads context), act chunk by chunk until success or the step limit.

The env contract used here (``icwm.envs.tabletop.TabletopEnv`` satisfies it):
``reset(seed=, init_state=) -> obs``, ``step(action[7]) -> obs`` (or a gym-style tuple
whose first element is obs), ``check_success() -> bool`` and ``set_camera(camera)``.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np

from icwm.envs.probe_targets import ProbeStrategy
from icwm.envs.psi import SystemConfig
from icwm.policy.base import Policy
from icwm.types import Ablation

NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)  # hold still, gripper open
FALSE_CONTEXT_ROTATION_DEG = 180.0


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Everything that defines one episode; picklable, so it crosses process boundaries."""

    suite: str
    task: str
    psi: dict[str, Any]  # SystemConfig.to_dict()
    episode: int  # index of the task's fixed initial state
    seed: int
    max_steps: int

    @property
    def system(self) -> SystemConfig:
        return SystemConfig.from_dict(self.psi)

    def rng(self) -> np.random.Generator:
        """Per-episode randomness (probing, context sampling) that does not depend on which
        worker runs the episode or in what order, so a resumed run matches a fresh one."""
        key = f"{self.task}|{SystemConfig.from_dict(self.psi).key}".encode()
        return np.random.default_rng([self.seed, self.episode, zlib.crc32(key)])


@dataclasses.dataclass(frozen=True)
class RolloutOptions:
    ablation: Ablation = "none"  # context ablation (false_context: probe under psi + 180 deg)
    strategy: ProbeStrategy = "random"  # probing strategy (icwm.envs.probe_targets)
    n_probes: int = 20
    wait_steps: int = 0  # no-op steps after reset (LIBERO lets objects settle for 10)
    execute_steps: int = 0  # actions of each chunk executed before replanning; 0: all


@dataclasses.dataclass
class EpisodeOutcome:
    success: bool
    steps: int
    decode_failures: int
    wall_s: float
    error: str | None = None
    frames: list[np.ndarray] = dataclasses.field(default_factory=list)


def _obs(step_result: Any) -> Any:
    return step_result[0] if isinstance(step_result, tuple) else step_result


FrameFn = Callable[[Any, Any], np.ndarray]  # (env, obs) -> [H, W, 3] uint8, for GIFs


def probe_context(env, policy: Policy, spec: EpisodeSpec, opts: RolloutOptions, rng):
    """The policy's probe pool for this episode, or None if it reads no context.

    false_context: the pool is recorded with the camera rotated 180 degrees about the
    workspace, i.e. clips from a different configuration than the one acted in.
    """
    if not policy.uses_context:
        return None
    psi = spec.system
    probe_psi = psi
    if opts.ablation == "false_context":
        probe_psi = psi.rotated(FALSE_CONTEXT_ROTATION_DEG)
        env.set_camera(probe_psi.camera)
    try:
        pool = policy.probe(env, n_probes=opts.n_probes, strategy=opts.strategy, rng=rng)
    finally:
        if probe_psi is not psi:
            env.set_camera(psi.camera)
    pool.psi = probe_psi.to_dict()
    return pool


def run_episode(
    env, policy: Policy, spec: EpisodeSpec, instruction: str, init_state: Any,
    opts: RolloutOptions, frame_fn: FrameFn | None = None,
) -> EpisodeOutcome:  # fmt: skip
    """Never raises for a failure inside the episode: the error is returned instead, and
    the episode counts as failed."""
    t0 = time.perf_counter()
    steps, failures0 = 0, 0
    frames: list[np.ndarray] = []
    try:
        rng = spec.rng()
        policy.reset()  # the hooks in icwm.policy.base's order; most are no-ops
        policy.reseed(rng)
        policy.bind(env)  # the scripted expert reads the env's privileged state
        policy.set_system(spec.system)  # the EXP baselines are told the camera
        failures0 = int(policy.decode_failures)
        obs = _obs(env.reset(seed=spec.seed, init_state=init_state))
        pool = probe_context(env, policy, spec, opts, rng)
        if pool is not None:
            # Probing leaves objects untouched, but the arm moved; start the task from the
            # exact fixed initial state so every policy sees the same episode.
            obs = _obs(env.reset(seed=spec.seed, init_state=init_state))
        policy.set_context(pool)
        for _ in range(opts.wait_steps):
            obs = _obs(env.step(NOOP_ACTION))
        if frame_fn is not None:
            frames.append(frame_fn(env, obs))
        success = bool(env.check_success())
        while not success and steps < spec.max_steps:
            chunk = np.asarray(policy.predict_action(obs, instruction), dtype=np.float32)
            if chunk.ndim != 2 or chunk.shape[-1] != 7 or len(chunk) == 0:
                raise ValueError(f"policy returned actions of shape {chunk.shape}, want [T, 7]")
            if opts.execute_steps:  # receding horizon: the chunk's first actions only
                chunk = chunk[: opts.execute_steps]
            for action in chunk:  # execute the chunk, then replan
                obs = _obs(env.step(np.clip(action, -1.0, 1.0)))
                steps += 1
                if frame_fn is not None:
                    frames.append(frame_fn(env, obs))
                success = bool(env.check_success())
                if success or steps >= spec.max_steps:
                    break
        error = None
    except Exception as e:  # noqa: BLE001 - recorded, the run goes on
        success = False
        tb = traceback.format_exc(limit=6)
        error = f"{type(e).__name__}: {e}\n{tb}"[-2000:]
    failures = int(policy.decode_failures) - failures0
    return EpisodeOutcome(success, steps, failures, time.perf_counter() - t0, error, frames)
