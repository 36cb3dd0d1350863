"""openpi compatibility: an unmodified openpi robot client drives a served ICWM policy.

openpi-client's ``WebsocketClientPolicy`` reads one metadata map on connect, then sends a
bare observation map per call and reads back a map with ``"actions"``; arrays travel as
``{"__ndarray__": True, "data", "dtype", "shape"}`` maps (``protocol.decode`` reads them,
``protocol.pack_openpi`` writes them). The keys used here:

    observation/image      [H, W, 3] uint8   (rgb policies; the server's obs_shape)
    observation/keypoints  [K, 2] float      (keypoint policies)
    observation/state      [P] float         (proprio; only where the policy reads it)
    prompt                 str               (the instruction)

other keys (a wrist image, ...) are ignored. The reply is ``{"actions": [T, 7] float32,
"icwm": {"phase", "pool_size", "probes"}, "server_timing": {...}}``.

Server-driven probing (an ``icwm`` policy whose session has no pool): the first calls of a
connection are answered with probing chunks instead of policy actions, and the observation
that comes back with the next call closes the clip. Chunks alternate between a random
straight move (``clip_steps`` actions of size ``step`` in a random xyz direction, gripper
open) and the same move reversed, so the arm stays near where it started. After
``probes`` clips the pool is installed and every later call gets the policy's chunk. The
robot must execute each probing chunk whole (openpi's ActionChunkBroker with
``action_horizon >= clip_steps``) and send the observation taken after it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icwm.serve.batching import InferCall
from icwm.serve.protocol import ProtocolError
from icwm.serve.schema import check_array, check_instruction
from icwm.serve.session import Session

OBS_PREFIX = "observation/"
GRIPPER_OPEN = -1.0


def is_openpi_message(message: dict[str, Any]) -> bool:
    """A bare observation map (no ``type``) is openpi; an icwm request has a ``type``."""
    return "type" not in message


class OpenpiSession:
    """Wraps a Session: openpi observation maps in, openpi replies out."""

    def __init__(self, session: Session, probes: int = 20, step: float = 0.5, seed: int = 0):
        self.session = session
        self.meta = session.meta
        self.probes = probes if self.meta.variant == "icwm" else 0
        self.step = float(step)
        self.clip_steps = self.meta.clip_steps or 5
        self.rng = np.random.default_rng(seed)
        self._open_clip: tuple[np.ndarray, np.ndarray] | None = None  # (start obs, actions)
        self._last_move: np.ndarray | None = None  # the outward clip to reverse next

    @property
    def probing(self) -> bool:
        return self.session.context_installs == 0 and self.session.pool_size < self.probes

    def handle(self, message: dict[str, Any]) -> dict[str, Any] | InferCall:
        """Checks everything first, so a refused call changes nothing."""
        s = self.session
        obs = self._observation(message)
        closing = self._open_clip is not None and s.pool_size < self.meta.max_pool_size
        probe_next = s.context_installs == 0 and s.pool_size + int(closing) < self.probes
        instruction = None
        if not probe_next:
            if "prompt" not in message:
                raise ProtocolError("an openpi observation needs a 'prompt' (the instruction)")
            instruction = check_instruction(message["prompt"])
        obs_bytes = obs[self.meta.obs_key].nbytes
        s._check_room(3 * obs_bytes + 28 * self.clip_steps)
        if self._open_clip is not None:
            self._close_clip(obs[self.meta.obs_key])
        if instruction is None:
            return self._probe_chunk(obs[self.meta.obs_key])
        return s.infer_call(obs, instruction)

    def _observation(self, message: dict[str, Any]) -> dict[str, np.ndarray]:
        m = self.meta
        key = OBS_PREFIX + m.obs_key
        if key not in message:
            raise ProtocolError(
                f"openpi observation is missing {key!r} ({m.obs_dtype} {list(m.obs_shape)})"
            )
        value = message[key]
        if isinstance(value, np.ndarray) and m.obs_dtype == "float32" and value.dtype == "float64":
            value = value.astype(np.float32)
        obs = {m.obs_key: check_array(value, key, m.obs_dtype, m.obs_shape)}
        if m.use_proprio or m.proprio_dim:
            state = message.get(OBS_PREFIX + "state")
            if isinstance(state, np.ndarray) and state.dtype.kind == "f":
                state = state.astype(np.float32)
            p = (m.proprio_dim,) if m.proprio_dim else (None,)
            obs["proprio"] = check_array(state, "observation/state", "float32", p)
        return obs

    def _probe_chunk(self, obs: np.ndarray) -> dict[str, Any]:
        if self._last_move is not None:  # come back: the reversed outward move
            actions = -self._last_move[::-1].copy()
            actions[:, 6] = GRIPPER_OPEN
            self._last_move = None
        else:
            direction = self.rng.normal(size=3)
            direction /= np.linalg.norm(direction) + 1e-12
            actions = np.zeros((self.clip_steps, 7), np.float32)
            actions[:, :3] = direction * self.step
            actions[:, 6] = GRIPPER_OPEN
            self._last_move = actions
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        self._open_clip = (obs, actions)
        return self._reply(actions, "probing")

    def _close_clip(self, end_obs: np.ndarray) -> None:
        start, actions = self._open_clip
        self._open_clip = None
        s = self.session
        if s.pool_size >= self.meta.max_pool_size:
            return
        s.start_obs.append(start)
        s.actions.append(actions)
        s.end_obs.append(end_obs)
        s._context_dirty = True  # installed at the first acting call

    def _reply(self, actions: np.ndarray, phase: str, timing: dict | None = None):
        return {
            "actions": actions,
            "icwm": {"phase": phase, "pool_size": self.session.pool_size, "probes": self.probes},
            "server_timing": dict(timing or {}),
        }

    def reply(self, reply: dict[str, Any]) -> dict[str, Any]:
        """A session reply (icwm format) -> the openpi reply map."""
        return self._reply(reply["actions"], "acting", reply.get("timing"))
