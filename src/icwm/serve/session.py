"""One robot's session on the server: its own policy copy, probe pool and context cache.

A session is created per websocket connection. The probe pool arrives whole
(``probe_clips``) or frame by frame (``probe_frame``); it is installed into the session's
policy with ``set_context`` once, when it changes, so the context cache (clip encodings,
key/value prefix) is computed once per session and reused by every ``infer``.

Sessions are independent: each holds a shallow copy of the served policy (sharing the
model weights) so that several robots with different viewpoints can be served at once.
A policy may define ``fork() -> Policy`` to control what a per-session copy shares.
"""

from __future__ import annotations

import contextlib
import copy
import threading
import time
from typing import Any

import numpy as np

from icwm.policy.base import Policy
from icwm.serve.protocol import ProtocolError
from icwm.serve.schema import (
    ServerMetadata,
    check_actions,
    check_array,
    check_fields,
    check_flag,
    check_instruction,
    check_obs_dict,
)
from icwm.types import ClipPool


def fork_policy(policy: Policy) -> Policy:
    """A per-session policy: ``policy.fork()`` if it has one, else a shallow copy (shared
    weights, own attributes, so ``set_context`` on one copy does not touch the others)."""
    fork = getattr(policy, "fork", None)
    return fork() if callable(fork) else copy.copy(policy)


def system_config(psi: dict[str, Any]):
    """The client's psi (optional) as a SystemConfig, or None if it sent none."""
    if not psi:
        return None
    from icwm.envs.psi import SystemConfig  # dataclasses only, no simulator

    try:
        cfg = SystemConfig.from_dict(psi)
        float(cfg.camera.azimuth_deg), float(cfg.camera.elevation_deg)  # noqa: B018
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"psi is not a SystemConfig dict: {e}") from None
    return cfg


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
    ):
        self.policy = policy
        self.meta = meta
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
    def handle(self, message: dict[str, Any]) -> dict[str, Any]:
        """One request -> one reply. Raises ProtocolError for bad input."""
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
        if not isinstance(psi, dict):
            raise ProtocolError("psi must be a map (or absent)")
        system_config(psi)  # checked before the pool changes
        append = check_flag(message, "append")
        if append and self.actions and self.actions[0].shape != actions.shape[1:]:
            raise ProtocolError(
                f"appended clips have {actions.shape[1]} actions each, the pool "
                f"has {len(self.actions[0])}"
            )
        if not append:
            self.start_obs, self.actions, self.end_obs = [], [], []
        if self.pool_size + n > m.max_pool_size:
            raise ProtocolError(
                f"pool would hold {self.pool_size + n} clips, more than "
                f"max_pool_size={m.max_pool_size}"
            )
        self.start_obs += list(start)
        self.actions += list(actions)
        self.end_obs += list(end)
        self.psi = psi
        self._pending = None
        t0 = time.perf_counter()
        self._install_context()  # compute the context cache now, not on the first infer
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
            self._pending = (obs, [], obs)
            return self._frame_reply()
        action = check_actions(action, "action", (m.action_dim,))
        if self._pending is None:
            raise ProtocolError(
                "probe_frame has an action but no clip was started: send a "
                "frame without 'action' first (the clip's start observation)"
            )
        start, acts, _ = self._pending
        acts.append(action)
        self._pending = (start, acts, obs)
        if clip_end:
            if self.actions and len(self.actions[0]) != len(acts):
                self._pending = None
                raise ProtocolError(
                    f"clip has {len(acts)} actions but the pool's clips have "
                    f"{len(self.actions[0])}; every clip needs the same count"
                )
            if self.pool_size >= m.max_pool_size:
                raise ProtocolError(f"pool is full (max_pool_size={m.max_pool_size})")
            self.start_obs.append(start)
            self.actions.append(np.stack(acts))
            self.end_obs.append(obs)
            self._pending = None
            self._context_dirty = True  # installed lazily, once, at the next infer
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

    def _infer(self, message: dict[str, Any]) -> dict[str, Any]:
        check_fields(message, ("obs", "instruction"), ())
        obs = check_obs_dict(message["obs"], self.meta)
        instruction = check_instruction(message["instruction"])
        timing: dict[str, float] = {}
        if self._context_dirty:
            t0 = time.perf_counter()
            self._install_context()
            timing["context_ms"] = _ms(t0)
        if self.context_installs == 0 and self.meta.variant == "icwm":
            raise ProtocolError(
                "this icwm policy needs the robot's probe pool first: send "
                "probe_clips (the whole pool) or probe_frame messages"
            )
        t0 = time.perf_counter()
        with self.model_lock:  # queue_ms: waiting for other sessions' model calls
            timing["queue_ms"] = _ms(t0)
            t0 = time.perf_counter()
            actions = self.policy.predict_action(obs, instruction)
        timing["infer_ms"] = _ms(t0)
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != self.meta.action_dim:
            raise RuntimeError(
                f"policy returned actions of shape {actions.shape}, "
                f"expected [T, {self.meta.action_dim}]"
            )
        return {"type": "actions", "actions": actions, "timing": timing}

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
        set_system = getattr(self.policy, "set_system", None)
        psi = system_config(self.psi) if callable(set_system) else None
        with self.model_lock:
            if psi is not None:  # the EXP baseline reads the camera angle from psi
                set_system(psi)
            self.policy.set_context(pool)
        self._context_dirty = False
        self.context_installs += 1

    def close(self) -> None:
        """Drop the pool and the policy copy's context (frees its cache)."""
        self.start_obs, self.actions, self.end_obs = [], [], []
        with contextlib.suppress(Exception), self.model_lock:
            self.policy.set_context(None)
