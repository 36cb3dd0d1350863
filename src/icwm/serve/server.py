"""The websocket policy server: one ``Session`` per connection, inference off the event loop.

    server = PolicyServer(policy, ServerOptions(port=8000))
    asyncio.run(server.serve_forever())        # or: with ServerThread(server) as url: ...

The event loop only decodes, validates, encodes and routes; every request's work (checks,
``set_context``, ``predict_action``) runs in a thread pool so a slow model never stalls
other connections' health checks or pings. The model is shared by all sessions (each has
a shallow policy copy), so calls into it are serialised with a lock unless
``serialize_inference=False``. Bad input gets an ``error`` frame; the server keeps going.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import hmac
import http
import logging
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from typing import Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from icwm.policy.base import Policy
from icwm.serve.protocol import PROTOCOL_VERSION, ProtocolError, error_message, pack, unpack
from icwm.serve.schema import ServerMetadata
from icwm.serve.session import Session, fork_policy

log = logging.getLogger("icwm.serve")
API_KEY_HEADER = "X-API-Key"  # or "Authorization: Bearer <key>"
HEALTH_PATH = "/healthz"


@dataclasses.dataclass(frozen=True)
class ServerOptions:
    host: str = "127.0.0.1"  # "0.0.0.0" to accept robots from the network
    port: int = 8000  # 0: any free port (tests)
    api_key: str | None = None  # if set, clients must send it (X-API-Key or Bearer)
    max_message_bytes: int = 32 * 2**20  # larger frames are refused with close code 1009
    workers: int = 4  # threads running requests
    serialize_inference: bool = True  # one model call at a time (models may not be thread-safe)
    ping_interval_s: float | None = 20.0


def _presented_key(request: Request) -> str | None:
    key = request.headers.get(API_KEY_HEADER)
    auth = request.headers.get("Authorization", "")
    if key is None and auth.lower().startswith("bearer "):
        key = auth[7:].strip()
    return key


class PolicyServer:
    def __init__(
        self,
        policy: Policy,
        options: ServerOptions = ServerOptions(),
        metadata: ServerMetadata | None = None,
        policy_factory: Callable[[], Policy] | None = None,
    ):
        self.options = options
        self.meta = metadata or ServerMetadata.from_policy(policy.metadata())
        # Each session gets its own policy copy; the base policy itself is never used.
        self._policy_factory = policy_factory or (lambda: fork_policy(policy))
        self._lock = threading.Lock() if options.serialize_inference else None
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=options.workers, thread_name_prefix="icwm-serve"
        )
        self.sessions: dict[str, Session] = {}
        self.stats = {"connections": 0, "requests": 0, "errors": 0, "faults": 0}
        self._server = None
        self.port: int | None = None

    # -- lifecycle ----------------------------------------------------------------------
    async def start(self) -> int:
        """Start listening; returns the bound port."""
        self._server = await serve(
            self._handle,
            self.options.host,
            self.options.port,
            process_request=self._process_request,
            max_size=self.options.max_message_bytes,
            compression=None,  # images and arrays barely compress; deflate costs CPU
            ping_interval=self.options.ping_interval_s,
        )
        self.port = self._server.sockets[0].getsockname()[1]
        log.info(
            "icwm policy server on ws://%s:%d (%s)", self.options.host, self.port, self.meta.variant
        )
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def serve_forever(self) -> None:
        await self.start()
        try:
            await self._server.serve_forever()
        finally:
            await self.stop()

    # -- HTTP: health check and API key -------------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        if self.options.api_key is not None:
            key = _presented_key(request)
            if key is None or not hmac.compare_digest(key.encode(), self.options.api_key.encode()):
                log.warning(
                    "rejected a connection from %s: bad or missing API key",
                    connection.remote_address,
                )
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    f"missing or wrong API key: send it in the {API_KEY_HEADER} header\n",
                )
        return None

    # -- websocket sessions -------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        session_id = uuid.uuid4().hex[:12]
        self.stats["connections"] += 1
        try:
            session = Session(self._policy_factory(), self.meta, self._lock)
        except Exception as e:
            log.exception("could not create a session")
            await ws.send(
                pack(
                    error_message(
                        f"server fault creating the session: {e}", None, traceback.format_exc()
                    )
                )
            )
            await ws.close(1011, "session creation failed")
            return
        self.sessions[session_id] = session
        try:
            await ws.send(
                pack(
                    {
                        "type": "metadata",
                        "metadata": self.meta.to_dict(),
                        "session_id": session_id,
                        "protocol_version": PROTOCOL_VERSION,
                    }
                )
            )
            async for raw in ws:
                reply = await self._reply(session, raw)
                await ws.send(reply)
        except ConnectionClosed:
            pass  # the robot went away (possibly mid-request): drop its session
        finally:
            self.sessions.pop(session_id, None)
            await loop.run_in_executor(self._executor, session.close)

    async def _reply(self, session: Session, raw: bytes | str) -> bytes:
        t0 = time.perf_counter()
        kind = None
        try:
            message = unpack(raw)
            kind = message["type"]
            loop = asyncio.get_running_loop()
            reply = await loop.run_in_executor(self._executor, session.handle, message)
        except ProtocolError as e:
            self.stats["errors"] += 1
            reply = error_message(str(e), kind)
        except Exception as e:
            self.stats["faults"] += 1
            log.exception("server fault handling %s", kind)
            reply = error_message(
                f"server fault: {type(e).__name__}: {e}", kind, traceback.format_exc()
            )
        self.stats["requests"] += 1
        reply.setdefault("timing", {})["server_ms"] = (time.perf_counter() - t0) * 1e3
        try:
            return pack(reply)
        except Exception as e:  # e.g. a policy returned something msgpack cannot carry
            self.stats["faults"] += 1
            return pack(
                error_message(f"server fault encoding the reply: {e}", kind, traceback.format_exc())
            )


class ServerThread:
    """Runs a PolicyServer on its own event loop in a background thread (tests, benchmarks,
    notebooks). ``with ServerThread(server) as url:`` -> ``ws://host:port``."""

    def __init__(self, server: PolicyServer, start_timeout_s: float = 10.0):
        self.server = server
        self._timeout = start_timeout_s
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="icwm-server", daemon=True)

    @property
    def url(self) -> str:
        return f"ws://{self.server.options.host}:{self.server.port}"

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            try:
                await self.server.start()
            except BaseException as e:
                self._error = e
                self._ready.set()
                return
            self._ready.set()
            await self._stop.wait()
            await self.server.stop()

        asyncio.run(main())

    def __enter__(self) -> str:
        self._thread.start()
        if not self._ready.wait(self._timeout):
            raise TimeoutError("the policy server did not start")
        if self._error is not None:
            raise RuntimeError(f"the policy server failed to start: {self._error}")
        return self.url

    def __exit__(self, *exc: Any) -> None:
        if self._loop is not None and self._stop is not None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)
