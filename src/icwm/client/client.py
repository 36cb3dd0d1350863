"""``PolicyClient``: the robot-side end of the policy server (numpy, msgpack, websockets).

    client = PolicyClient("ws://gpu-host:8000")  # API key: api_key= or $ICWM_API_KEY
    client.probe(robot)                       # probing phase -> the server holds the pool
    while not done:
        for a in client.infer(robot.get_observation(), "put the red block in the bowl"):
            robot.move_ee_delta(a)

The client keeps its own copy of the probe pool: if the connection drops, it reconnects
with exponential back-off and sends the pool again before retrying the request, so a
network blip costs one round trip, not a new probing phase. A reply that does not come
within ``timeout_s`` is different: the server may still be working on the request, so the
client does not resend it; it raises ``TimeoutError`` at once and drops the connection (a
late reply must not be taken for the next one's); the next request reconnects.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from icwm.client.robot import RobotInterface, probe
from icwm.serve.protocol import ServerError, pack, unpack

log = logging.getLogger("icwm.client")


class PolicyClient:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        max_retries: int = 6,
        backoff_s: float = 0.25,
        max_backoff_s: float = 8.0,
        timeout_s: float = 60.0,
        max_message_bytes: int = 32 * 2**20,
    ):
        self.url = url
        self.api_key = api_key if api_key is not None else os.environ.get("ICWM_API_KEY")
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.timeout_s = timeout_s
        self.max_message_bytes = max_message_bytes
        self._ws: ClientConnection | None = None
        self._pool: dict[str, Any] | None = None  # replayed after a reconnect
        self.metadata: dict[str, Any] = {}
        self.session_id: str | None = None
        self.last_timing: dict[str, float] = {}
        self.reconnects = 0
        self.timeouts = 0
        self._connect()

    # -- connection ---------------------------------------------------------------------
    def _open(self) -> None:
        headers = {"X-API-Key": self.api_key} if self.api_key else None
        self._ws = connect(
            self.url,
            additional_headers=headers,
            open_timeout=self.timeout_s,
            max_size=self.max_message_bytes,
            compression=None,
            proxy=None,  # the policy host is reached directly, never through a proxy
        )
        hello = unpack(self._ws.recv(timeout=self.timeout_s))
        if hello["type"] == "error":
            raise ServerError(hello.get("message", "?"), None, hello.get("code", "server_fault"))
        if hello["type"] != "metadata":
            raise ServerError(f"expected a metadata message on connect, got {hello['type']!r}")
        self.metadata = hello["metadata"]
        self.session_id = hello.get("session_id")

    def _connect(self) -> None:
        """Open the connection, retrying with exponential back-off (a wrong API key or
        any other refused handshake is not retried: it will not fix itself)."""
        delay = self.backoff_s
        for attempt in range(self.max_retries + 1):
            try:
                self._open()
                return
            except InvalidStatus as e:
                status = e.response.status_code
                body = e.response.body.decode(errors="replace").strip()
                raise ConnectionRefusedError(
                    f"server refused the connection ({status}): {body}"
                ) from None
            except (OSError, InvalidHandshake, TimeoutError, ConnectionClosed) as e:
                if attempt == self.max_retries:
                    raise ConnectionError(
                        f"could not reach the policy server at {self.url} after "
                        f"{attempt + 1} attempts: {e}"
                    ) from e
                log.warning("connecting to %s failed (%s); retrying in %.2fs", self.url, e, delay)
                time.sleep(delay)
                delay = min(delay * 2, self.max_backoff_s)

    def _reconnect(self) -> None:
        self.close()
        self._connect()
        self.reconnects += 1
        if self._pool is not None:  # the new session starts empty: give it the pool again
            self._roundtrip({"type": "probe_clips", **self._pool})

    def close(self) -> None:
        if self._ws is not None:
            with contextlib.suppress(Exception):  # already broken: nothing to clean up
                self._ws.close()
            self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- requests -----------------------------------------------------------------------
    def _roundtrip(self, message: dict[str, Any]) -> dict[str, Any]:
        if self._ws is None:
            raise ConnectionError("not connected (an earlier request timed out or was closed)")
        self._ws.send(pack(message))
        try:
            raw = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self.timeouts += 1
            self.close()  # a late reply would be read as the next request's
            raise TimeoutError(
                f"no reply to {message.get('type')!r} within {self.timeout_s}s; the request "
                "was not resent (the server may still run it); the next request reconnects"
            ) from None
        reply = unpack(raw)
        self.last_timing = reply.get("timing", {})
        if reply["type"] == "error":
            raise ServerError(
                reply.get("message", "?"), reply.get("request"), reply.get("code", "bad_request")
            )
        return reply

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request; on a dropped connection reconnect (replaying the pool) and
        retry once. A timeout raises TimeoutError and is not retried. Error frames raise
        ServerError with the server's message and error code."""
        if self._ws is None:
            self._reconnect()
        try:
            return self._roundtrip(message)
        except TimeoutError:
            raise
        except (ConnectionClosed, OSError) as e:
            log.warning("connection lost (%s); reconnecting", e)
            self._reconnect()
            return self._roundtrip(message)

    def send_pool(
        self,
        start_obs: np.ndarray,
        actions: np.ndarray,
        end_obs: np.ndarray,
        psi: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Install a probe pool (start_obs [M, ...obs], actions [M, K, 7], end_obs)."""
        pool = {
            "start_obs": np.asarray(start_obs),
            "actions": np.asarray(actions, np.float32),
            "end_obs": np.asarray(end_obs),
            "psi": psi or {},
        }
        reply = self.request({"type": "probe_clips", **pool})
        self._pool = pool
        return reply

    def probe(
        self,
        robot: RobotInterface,
        n_probes: int = 20,
        strategy: str = "random",
        clip_steps: int | None = None,
        step: float = 0.5,
        seed: int | None = None,
        stream: bool = False,
    ) -> dict[str, Any]:
        """Run the probing phase on ``robot`` and install the pool on the server.
        ``clip_steps`` defaults to what the served policy was trained with; ``stream``
        sends every frame while the robot moves (``probe_frame``) instead of the whole
        pool at the end (a connection lost mid-stream raises: probe again). Returns the
        server's last reply (``pool_size``, timing)."""
        clip_steps = clip_steps or self.metadata.get("clip_steps") or 5
        obs_key = self.metadata["obs_key"]
        replies: list[dict[str, Any]] = []

        def stream_frame(obs: np.ndarray, action: np.ndarray | None, clip_end: bool) -> None:
            msg: dict[str, Any] = {"type": "probe_frame", "obs": obs}
            if action is not None:
                msg.update(action=action, clip_end=clip_end)
            replies.append(self._roundtrip(msg))

        t0 = time.perf_counter()
        if stream:  # a new probing phase replaces the server's pool, frame by frame
            self.reset(clear_pool=True)
        start, actions, end = probe(
            robot,
            obs_key,
            n_probes,
            clip_steps,
            strategy,
            step,
            seed,
            on_frame=stream_frame if stream else None,
        )
        if stream:
            self._pool = {"start_obs": start, "actions": actions, "end_obs": end, "psi": {}}
            reply = replies[-1]
        else:
            reply = self.send_pool(start, actions, end)
        reply["probe_s"] = time.perf_counter() - t0
        return reply

    def infer(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """obs dict (see ``metadata['obs_key']``) -> action chunk [T, 7] float32."""
        return self.request({"type": "infer", "obs": obs, "instruction": instruction})["actions"]

    def reset(self, clear_pool: bool = False) -> dict[str, Any]:
        """Start a new episode (the pool is kept unless ``clear_pool``)."""
        if clear_pool:
            self._pool = None
        return self.request({"type": "reset", "clear_pool": clear_pool})
