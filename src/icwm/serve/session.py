"""One robot's session on the server: its own policy copy, probe pool and context cache.

A session is created per websocket connection. The probe pool arrives whole
(``probe_clips``) or frame by frame (``probe_frame``); it is installed into the session's
policy with ``set_context`` once, when it changes, so the context cache (clip encodings,
key/value prefix) is computed once per session and reused by every ``infer``.

Sessions are independent: each holds a shallow copy of the served policy (sharing the
model weights) so that several robots with different viewpoints can be served at once:
``Policy.fork()`` (a shallow copy unless the policy says otherwise).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from typing import Any

import numpy as np

from icwm.policy.base import Policy
from icwm.serve.batching import InferCall
from icwm.serve.protocol import LimitError, ProtocolError
from icwm.serve.schema import (
    ServerMetadata,
    check_actions,
    check_array,
    check_fields,
    check_flag,
    check_instruction,
    check_obs_dict,
    check_psi,
)
from icwm.types import ClipPool


@dataclasses.dataclass(frozen=True)
class SessionLimits:
    """Per-session bounds (what one robot may make the server hold)."""

    max_session_bytes: int = 64 * 2**20  # the pool plus the clip being streamed
    max_clip_steps: int = 256  # actions per clip when the policy does not fix clip_steps


def check_policy(policy: Any) -> Policy:
    """``policy`` if it is an ``icwm.policy.base.Policy``, else a TypeError saying how."""
    if not isinstance(policy, Policy):
        raise TypeError(
            f"the server needs an icwm.policy.base.Policy, got {type(policy).__name__}: "
            "subclass Policy (predict_action and metadata; the other hooks are optional)"
        )
    return policy


def fork_policy(policy: Policy) -> Policy:
    """A per-session policy: ``policy.fork()`` (by default a shallow copy: shared weights,
    own attributes, so ``set_context`` on one copy does not touch the others)."""
    return check_policy(policy).fork()


def system_config(psi: dict[str, Any]):
    """The client's psi (optional) as a SystemConfig, or None if it sent none."""
    return check_psi(psi)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class Session:
    """Handles one client's requests. Not thread-safe by itself: the server runs one
    request of a session at a time; ``model_lock`` serialises the model across sessions."""

    def __init__(
        self,
        policy: Policy,
        meta: ServerMetadata,
        model_lock: threading.Lock | contextlib.nullcontext | None = None,
        limits: SessionLimits = SessionLimits(),
    ):
        self.policy = policy
        self.meta = meta
        self.limits = limits
        self.model_lock = model_lock if model_lock is not None else contextlib.nullcontext()
        self.start_obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.end_obs: list[np.ndarray] = []
        self.psi: dict[str, Any] = {}
        self._pending: tuple[np.ndarray, list[np.ndarray], np.ndarray] | None = None
        self._context_dirty = False
        self.context_installs = 0  # how often set_context ran (the cache was rebuilt)
        self.requests = 0

    # -- dispatch -----------------------------------------------------------------------
    def handle(self, message: dict[str, Any]) -> dict[str, Any] | InferCall:
        """One request -> one reply, or for ``infer`` the model call to run (the server
        runs it, batched with other sessions' calls). Raises ProtocolError for bad input;
        a refused request leaves the session as it was."""
        self.requests += 1
        kind = message["type"]
        handler = {
            "probe_clips": self._probe_clips,
            "probe_frame": self._probe_frame,
            "infer": self._infer,
            "reset": self._reset,
            "metadata": self._metadata,
        }.get(kind)
        if handler is None:
            raise ProtocolError(
                f"unknown message type {kind!r}; valid: "
                "['infer', 'metadata', 'probe_clips', 'probe_frame', 'reset']"
            )
        return handler(message)

    @property
    def pool_size(self) -> int:
        return len(self.start_obs)

    @property
    def clip_steps(self) -> int | None:
        """The actions per clip every clip must have (the policy's, else the pool's)."""
        return self.meta.clip_steps or (len(self.actions[0]) if self.actions else None)

    def held_bytes(self) -> int:
        """What this session's pool and pending clip hold in memory."""
        pool = sum(a.nbytes for xs in (self.start_obs, self.actions, self.end_obs) for a in xs)
        if self._pending is not None:
            start, acts, _ = self._pending
            pool += 2 * start.nbytes + sum(a.nbytes for a in acts)
        return pool

    def _check_room(self, extra_bytes: int) -> None:
        total = self.held_bytes() + extra_bytes
        if total > self.limits.max_session_bytes:
            raise LimitError(
                f"the session would hold {total / 2**20:.1f} MiB, more than "
                f"max_session_bytes={self.limits.max_session_bytes / 2**20:.1f} MiB"
            )

    def pool(self) -> ClipPool | None:
        if not self.start_obs:
            return None
        return ClipPool(
            np.stack(self.start_obs), np.stack(self.actions), np.stack(self.end_obs), self.psi
        )

    # -- requests -----------------------------------------------------------------------
    def _metadata(self, message: dict[str, Any]) -> dict[str, Any]:
        check_fields(message, (), ())
        return {"type": "metadata", "metadata": self.meta.to_dict(), "timing": {}}

    def _probe_clips(self, message: dict[str, Any]) -> dict[str, Any]:
        check_fields(message, ("start_obs", "actions", "end_obs"), ("psi", "append"))
        m, obs_shape = self.meta, self.meta.obs_shape
        start = check_array(message["start_obs"], "start_obs", m.obs_dtype, (None, *obs_shape))
        n = len(start)
        end = check_array(message["end_obs"], "end_obs", m.obs_dtype, (n, *obs_shape))
        actions = check_actions(message["actions"], "actions", (n, None, m.action_dim))
        if n == 0 or actions.shape[1] == 0:
            raise ProtocolError(
                f"probe_clips needs at least one clip of at least one action, "
                f"got actions of shape {tuple(actions.shape)}"
            )
        psi = message.get("psi")
        psi = {} if psi is None else psi
        check_psi(psi)  # checked before the pool changes
        append = check_flag(message, "append")
        k = self.clip_steps if append or self.meta.clip_steps else None
        if k is not None and actions.shape[1] != k:
            raise ProtocolError(
                f"probe clips have {actions.shape[1]} actions each, expected {k} "
                f"({'the policy' if self.meta.clip_steps else 'the pool'}'s clip_steps)"
            )
        if actions.shape[1] > self.limits.max_clip_steps:
            raise LimitError(f"clips longer than max_clip_steps={self.limits.max_clip_steps}")
        size = (self.pool_size if append else 0) + n
        if size > m.max_pool_size:
            raise LimitError(
                f"pool would hold {size} clips, more than max_pool_size={m.max_pool_size}"
            )
        kept = self.held_bytes() if append else 0
        new_bytes = start.nbytes + actions.nbytes + end.nbytes
        if kept + new_bytes > self.limits.max_session_bytes:
            raise LimitError(
                f"the pool would hold {(kept + new_bytes) / 2**20:.1f} MiB, more than "
                f"max_session_bytes={self.limits.max_session_bytes / 2**20:.1f} MiB"
            )
        old = (self.start_obs, self.actions, self.end_obs, self.psi)
        self.start_obs = (self.start_obs if append else []) + list(start)
        self.actions = (self.actions if append else []) + list(actions)
        self.end_obs = (self.end_obs if append else []) + list(end)
        self.psi = psi
        t0 = time.perf_counter()
        try:
            self._install_context()  # compute the context cache now, not on the first infer
        except Exception:
            self.start_obs, self.actions, self.end_obs, self.psi = old
            self._restore_context()
            raise
        self._pending = None
        return {
            "type": "ok",
            "request": "probe_clips",
            "pool_size": self.pool_size,
            "timing": {"context_ms": _ms(t0)},
        }

    def _probe_frame(self, message: dict[str, Any]) -> dict[str, Any]:
        """A frame without ``action`` starts a clip (its o_start); a frame with ``action``
        extends it; ``clip_end: true`` makes that frame the clip's o_end."""
        check_fields(message, ("obs",), ("action", "clip_end"))
        m = self.meta
        obs = check_array(message["obs"], "obs", m.obs_dtype, m.obs_shape)
        action = message.get("action")
        clip_end = check_flag(message, "clip_end")
        if action is None:
            if clip_end:
                raise ProtocolError("a probe_frame that ends a clip needs the action before it")
            dropped = self._pending
            self._pending = None
            try:
                self._check_room(2 * obs.nbytes)
            except LimitError:
                self._pending = dropped
                raise
            self._pending = (obs, [], obs)
            return self._frame_reply()
        action = check_actions(action, "action", (m.action_dim,))
        if self._pending is None:
            raise ProtocolError(
                "probe_frame has an action but no clip was started: send a "
                "frame without 'action' first (the clip's start observation)"
            )
        start, acts, _ = self._pending
        n = len(acts) + 1
        k = self.clip_steps
        limit = k if k is not None else self.limits.max_clip_steps
        if n > limit:
            raise LimitError(
                f"the clip would have {n} actions, more than {limit} "
                f"({'clip_steps' if k is not None else 'max_clip_steps'}): end it with clip_end"
            )
        if clip_end:
            if k is not None and n != k:
                raise ProtocolError(
                    f"clip has {n} actions but clips have {k} (clip_steps); "
                    "every clip needs the same count"
                )
            if self.pool_size >= m.max_pool_size:
                raise LimitError(f"pool is full (max_pool_size={m.max_pool_size})")
            self._check_room(action.nbytes)
            self.start_obs.append(start)
            self.actions.append(np.stack([*acts, action]))
            self.end_obs.append(obs)
            self._pending = None
            self._context_dirty = True  # installed lazily, once, at the next infer
            return self._frame_reply()
        self._check_room(action.nbytes)
        self._pending = (start, [*acts, action], obs)
        return self._frame_reply()

    def _frame_reply(self) -> dict[str, Any]:
        pending = 0 if self._pending is None else len(self._pending[1])
        return {
            "type": "ok",
            "request": "probe_frame",
            "pool_size": self.pool_size,
            "pending_actions": pending,
            "timing": {},
        }

    def _infer(self, message: dict[str, Any]) -> InferCall:
        check_fields(message, ("obs", "instruction"), ())
        obs = check_obs_dict(message["obs"], self.meta)
        instruction = check_instruction(message["instruction"])
        return self.infer_call(obs, instruction)

    def infer_call(self, obs: dict[str, np.ndarray], instruction: str) -> InferCall:
        """The model call for checked ``obs`` (installing a streamed pool first)."""
        timing: dict[str, float] = {}
        if self.context_installs == 0 and self.meta.variant == "icwm" and not self.start_obs:
            raise ProtocolError(
                "this icwm policy needs the robot's probe pool first: send "
                "probe_clips (the whole pool) or probe_frame messages"
            )
        if self._context_dirty:
            t0 = time.perf_counter()
            try:
                self._install_context()
            except Exception:
                self._restore_context()  # the policy keeps a consistent (older) context
                raise
            timing["context_ms"] = _ms(t0)
        return InferCall(self.policy, obs, instruction, self.meta.action_dim, timing)

    def _reset(self, message: dict[str, Any]) -> dict[str, Any]:
        """A new episode: the policy forgets per-episode state; the pool is kept (it belongs
        to the configuration, not the episode) unless ``clear_pool``."""
        check_fields(message, (), ("clear_pool",))
        clear_pool = check_flag(message, "clear_pool")
        with self.model_lock:
            self.policy.reset()
        if clear_pool:
            self.start_obs, self.actions, self.end_obs, self.psi = [], [], [], {}
            self._pending = None
            self._context_dirty = False
            self.context_installs = 0
            with self.model_lock:
                self.policy.set_context(None)
        return {"type": "ok", "request": "reset", "pool_size": self.pool_size, "timing": {}}

    def _install_context(self) -> None:
        pool = self.pool()
        psi = system_config(self.psi)
        with self.model_lock:
            if psi is not None:  # the EXP baselines read the camera from psi (others: no-op)
                self.policy.set_system(psi)
            self.policy.set_context(pool)
        self._context_dirty = False
        self.context_installs += 1

    def _restore_context(self) -> None:
        """After a failed install: the policy gets back the pool the session holds."""
        with contextlib.suppress(Exception), self.model_lock:
            self.policy.set_context(self.pool() if self.context_installs else None)

    def close(self) -> None:
        """Drop the pool and the policy copy's context (frees its cache)."""
        self.start_obs, self.actions, self.end_obs = [], [], []
        self._pending = None
        with contextlib.suppress(Exception), self.model_lock:
            self.policy.set_context(None)
