"""The websocket policy server: one ``Session`` per connection, nothing heavy on the event loop.

    server = PolicyServer(policy, ServerOptions(port=8000))
    asyncio.run(server.serve_forever())        # or: with ServerThread(server) as url: ...

The event loop only routes frames: decoding (bounded by ``DecodeLimits``), validation,
the session's bookkeeping and encoding run in a thread pool, and model calls run on the
``InferenceRunner`` thread, which batches the calls of several sessions into one forward
pass. So a hostile frame or a slow model never stalls other robots or ``/healthz``.

Bounds (all in ``ServerOptions``): bytes per frame, frames buffered per connection
(``max_queue``), connections, bytes per session, idle time per connection, and the cost of
decoding one message. Bad input gets a typed, size-bounded ``error`` frame and changes
nothing; a server fault is logged with a traceback under an id, and the client only gets
the id. Each connection speaks the icwm protocol or openpi's (``protocol="auto"``: decided
by its first message; see ``icwm.serve.openpi``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import hmac
import http
import ipaddress
import logging
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, Literal

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from icwm.policy.base import Policy
from icwm.serve.batching import InferCall, InferenceRunner
from icwm.serve.openpi import OpenpiSession, is_openpi_message
from icwm.serve.protocol import (
    PROTOCOL_VERSION,
    DecodeLimits,
    ProtocolError,
    decode,
    error_message,
    pack,
    pack_openpi,
)
from icwm.serve.schema import ServerMetadata
from icwm.serve.session import Session, SessionLimits, check_policy, fork_policy

log = logging.getLogger("icwm.serve")
API_KEY_HEADER = "X-API-Key"  # or "Authorization: Bearer <key>" / "Authorization: Api-Key <key>"
HEALTH_PATH = "/healthz"
Protocol = Literal["auto", "icwm", "openpi"]


@dataclasses.dataclass(frozen=True)
class ServerOptions:
    host: str = "127.0.0.1"  # "0.0.0.0" to accept robots from the network
    port: int = 8000  # 0: any free port (tests)
    api_key: str | None = None  # if set, clients must send it (X-API-Key, Bearer or Api-Key)
    max_message_bytes: int = 32 * 2**20  # larger frames are refused with close code 1009
    max_queue: int = 2  # frames buffered per connection before reading pauses
    max_connections: int = 32  # more are refused with HTTP 503
    idle_timeout_s: float | None = 600.0  # a connection silent this long is closed
    max_session_bytes: int = 64 * 2**20  # a session's pool + streamed clip
    limits: DecodeLimits = DecodeLimits()  # what one message may cost to decode
    workers: int = 4  # threads decoding, validating and encoding
    serialize_inference: bool = True  # model calls on one thread (batched); False: concurrent
    max_batch: int = 16  # infer calls of different sessions in one forward pass (1: off)
    batch_window_ms: float = 20.0  # longest wait for the rest of the last batch's sessions
    protocol: Protocol = "auto"  # auto: icwm or openpi, by each connection's first message
    openpi_probes: int = 20  # server-driven probe clips for openpi clients (0: none)
    openpi_probe_step: float = 0.5  # size of a probing action
    ping_interval_s: float | None = 20.0
    close_timeout_s: float = 10.0  # how long closing waits for the peer's close frame


def _presented_key(request: Request) -> str | None:
    key = request.headers.get(API_KEY_HEADER)
    auth = request.headers.get("Authorization", "")
    for scheme in ("bearer ", "api-key "):
        if key is None and auth.lower().startswith(scheme):
            key = auth[len(scheme) :].strip()
    return key


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclasses.dataclass
class _Connection:
    session: Session
    protocol: str | None = None  # "icwm" | "openpi" once known
    openpi: OpenpiSession | None = None


class PolicyServer:
    def __init__(
        self,
        policy: Policy,
        options: ServerOptions = ServerOptions(),
        metadata: ServerMetadata | None = None,
        policy_factory: Callable[[], Policy] | None = None,
    ):
        check_policy(policy)
        self.options = options
        self.meta = metadata or ServerMetadata.from_policy(policy.metadata())
        # Each session gets its own policy copy; the base policy itself is never used.
        self._policy_factory = policy_factory or (lambda: fork_policy(policy))
        self._lock = threading.Lock() if options.serialize_inference else None
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=options.workers, thread_name_prefix="icwm-serve"
        )
        self.runner = (
            InferenceRunner(self._lock, options.max_batch, options.batch_window_ms)
            if options.serialize_inference
            else None
        )
        self._session_limits = SessionLimits(max_session_bytes=options.max_session_bytes)
        self.sessions: dict[str, Session] = {}
        self.stats = {"connections": 0, "requests": 0, "errors": 0, "faults": 0, "refused": 0}
        self._server = None
        self.port: int | None = None

    # -- lifecycle ----------------------------------------------------------------------
    async def start(self) -> int:
        """Start listening; returns the bound port."""
        o = self.options
        self._server = await serve(
            self._handle, o.host, o.port, process_request=self._process_request,
            max_size=o.max_message_bytes, max_queue=o.max_queue,
            compression=None,  # images and arrays barely compress; deflate costs CPU
            ping_interval=o.ping_interval_s, close_timeout=o.close_timeout_s,
        )  # fmt: skip
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("icwm policy server on ws://%s:%d (%s)", o.host, self.port, self.meta.variant)
        if o.api_key is None and not is_loopback(o.host):
            log.warning(
                "serving on %s without an API key: anyone who reaches port %d can use the "
                "policy. Set ICWM_API_KEY (or --api-key-file); ws:// is not encrypted, so "
                "across untrusted networks put it behind TLS (wss://) or an SSH tunnel",
                o.host,
                self.port,
            )
        return self.port

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self.runner is not None:
            self.runner.close()
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def serve_forever(self) -> None:
        await self.start()
        try:
            await self._server.serve_forever()
        finally:
            await self.stop()

    # -- HTTP: health check, API key, connection cap ------------------------------------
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
        if len(self.sessions) >= self.options.max_connections:
            self.stats["refused"] += 1
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"server busy: {self.options.max_connections} connections (max_connections)\n",
            )
        return None

    # -- websocket sessions -------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        if len(self.sessions) >= self.options.max_connections:  # raced past the HTTP check
            self.stats["refused"] += 1
            await ws.close(1013, "server busy (max_connections)")
            return
        loop = asyncio.get_running_loop()
        session_id = uuid.uuid4().hex[:12]
        self.stats["connections"] += 1
        try:
            session = Session(self._policy_factory(), self.meta, self._lock, self._session_limits)
        except Exception:
            fault = uuid.uuid4().hex[:8]
            log.exception("server fault %s: could not create a session", fault)
            reply = error_message(
                f"server fault {fault} creating the session", None, "server_fault"
            )
            await ws.send(pack(reply))
            await ws.close(1011, "session creation failed")
            return
        self.sessions[session_id] = session
        conn = _Connection(
            session, None if self.options.protocol == "auto" else self.options.protocol
        )
        try:
            hello = {
                "type": "metadata",
                "metadata": self.meta.to_dict(),
                "session_id": session_id,
                "protocol_version": PROTOCOL_VERSION,
            }
            await ws.send(pack(hello))
            while True:
                try:
                    raw = await asyncio.wait_for(ws.recv(), self.options.idle_timeout_s)
                except TimeoutError:
                    log.info(
                        "closing session %s: idle for %ss", session_id, self.options.idle_timeout_s
                    )
                    await ws.close(1001, "idle timeout")
                    break
                await ws.send(await self._reply(conn, raw))
        except ConnectionClosed:
            pass  # the robot went away (possibly mid-request): drop its session
        finally:
            self.sessions.pop(session_id, None)
            await loop.run_in_executor(self._executor, session.close)

    def _route(self, conn: _Connection, raw: bytes | str) -> tuple[str | None, Any]:
        """Decode and handle one frame (in a worker thread): (request kind, reply or call)."""
        message = decode(raw, self.options.limits)
        if conn.protocol is None:
            conn.protocol = "openpi" if is_openpi_message(message) else "icwm"
        if conn.protocol == "openpi":
            if conn.openpi is None:
                o = self.options
                conn.openpi = OpenpiSession(conn.session, o.openpi_probes, o.openpi_probe_step)
            return "openpi", conn.openpi.handle(message)
        kind = message.get("type")
        if not isinstance(kind, str):
            raise ProtocolError("a message needs a string 'type' field")
        return kind, conn.session.handle(message)

    async def _reply(self, conn: _Connection, raw: bytes | str) -> bytes | str:
        t0 = time.perf_counter()
        loop = asyncio.get_running_loop()
        kind = None
        try:
            kind, out = await loop.run_in_executor(self._executor, self._route, conn, raw)
            if isinstance(out, InferCall):
                out = await self._run_call(out)
            if conn.protocol == "openpi" and "actions" in out and "icwm" not in out:
                out = conn.openpi.reply(out)
        except ProtocolError as e:
            self.stats["errors"] += 1
            out = error_message(str(e), kind, e.code)
        except Exception:
            self.stats["faults"] += 1
            fault = uuid.uuid4().hex[:8]
            log.exception("server fault %s handling %s", fault, kind)
            out = error_message(f"server fault {fault}; see the server log", kind, "server_fault")
        self.stats["requests"] += 1
        timing = out.setdefault("server_timing" if conn.protocol == "openpi" else "timing", {})
        timing["server_ms"] = (time.perf_counter() - t0) * 1e3
        try:
            return await loop.run_in_executor(self._executor, self._encode, conn, out)
        except Exception:  # e.g. a policy returned something msgpack cannot carry
            self.stats["faults"] += 1
            fault = uuid.uuid4().hex[:8]
            log.exception("server fault %s encoding the reply to %s", fault, kind)
            error = error_message(f"server fault {fault} encoding the reply", kind, "server_fault")
            return self._encode(conn, error)

    async def _run_call(self, call: InferCall) -> dict[str, Any]:
        if self.runner is not None:
            return await asyncio.wrap_future(self.runner.submit(call))

        def direct() -> dict[str, Any]:
            t0 = time.perf_counter()
            actions = call.policy.predict_action(call.obs, call.instruction)
            call.timing["infer_ms"] = (time.perf_counter() - t0) * 1e3
            return call.reply(actions)

        return await asyncio.get_running_loop().run_in_executor(self._executor, direct)

    @staticmethod
    def _encode(conn: _Connection, out: dict[str, Any]) -> bytes | str:
        if conn.protocol != "openpi":
            return pack(out)
        if out.get("type") == "error":  # openpi clients raise on a text frame
            return f"icwm serve error [{out['code']}]: {out['message']}"
        return pack_openpi(out)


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
