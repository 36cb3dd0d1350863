"""``icwm serve``: serve a trained checkpoint (or the echo test policy) over websockets."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
from typing import Literal

from icwm.errors import UserError, check_choice, check_min, check_range
from icwm.policy.base import DEFAULT_GEOMETRY, GeometryClips, GeometryReads
from icwm.serve.server import PolicyServer, ServerOptions
from icwm.types import ObsMode

log = logging.getLogger("icwm.serve")


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    checkpoint: str | None = None  # a training run directory (icwm train's output)
    policy: Literal["checkpoint", "echo"] = "checkpoint"  # echo: smoke-test a robot setup
    # an icwm checkpoint read through its clips' geometry (icwm_geo): the TCP detector
    # (`icwm train tcp-detector`; ray_source clips_geometry). None: the learned estimate.
    tcp_detector: str | None = None
    # with --tcp-detector: what the clips' geometry reads, from which clips (ModelPolicy)
    geometry_reads: GeometryReads = "azimuth"
    geometry_clips: GeometryClips = "drawn"
    geometry_outliers: float = 0.0  # > 0: read again without clips this many medians off
    host: str = "127.0.0.1"  # 0.0.0.0 to accept robots from the network
    port: int = 8000
    # The key clients must send (X-API-Key / Bearer / openpi's Api-Key). Prefer
    # $ICWM_API_KEY or --api-key-file: a key on the command line is visible in `ps`.
    api_key: str | None = None
    api_key_file: str | None = None  # a file holding the key (first line)
    protocol: Literal["auto", "icwm", "openpi"] = "auto"  # auto: by each client's first message
    openpi_probes: int = 20  # probe clips the server drives for an openpi client (icwm policy)
    max_message_mb: float = 32.0
    max_queue: int = 2  # frames buffered per connection
    max_connections: int = 32
    max_session_mb: float = 64.0  # a session's probe pool and streamed clip
    idle_timeout_s: float = 600.0  # close connections silent this long (0: never)
    workers: int = 4
    serialize_inference: bool = True  # model calls on one thread, batched across sessions
    max_batch: int = 16  # sessions' infer calls per forward pass (1: no batching)
    batch_window_ms: float = 20.0  # longest wait for the rest of the last batch (0: none)
    echo_obs_mode: ObsMode = "rgb"
    echo_obs_shape: tuple[int, ...] = (64, 64, 3)
    echo_delay_ms: float = 0.0  # the echo policy's stand-in for model compute (benchmarks)
    log_level: str = "INFO"

    def __post_init__(self) -> None:  # checked before any model is loaded
        check_range("ServeConfig", "port", self.port, 1, 65535)
        check_min("ServeConfig", "workers", self.workers, 1)
        if not self.max_message_mb > 0:
            raise UserError(f"ServeConfig.max_message_mb must be > 0, got {self.max_message_mb}")
        check_choice("ServeConfig", "log_level", self.log_level.upper(), LOG_LEVELS)
        if not self.host.strip():
            raise UserError("ServeConfig.host must not be empty (127.0.0.1, 0.0.0.0, a name)")
        geometry = (self.geometry_reads, self.geometry_clips) != DEFAULT_GEOMETRY
        if (geometry or self.geometry_outliers) and not self.tcp_detector:
            raise UserError(
                "ServeConfig: --geometry-reads / --geometry-clips / --geometry-outliers say "
                "how the clips' geometry is read; they need --tcp-detector DIR"
            )
        check_min("ServeConfig", "geometry_outliers", self.geometry_outliers, 0)


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def build_policy(cfg: ServeConfig):
    if cfg.policy == "echo":
        from icwm.serve.echo_policy import ContextEchoPolicy

        return ContextEchoPolicy(
            obs_mode=cfg.echo_obs_mode, obs_shape=cfg.echo_obs_shape, delay_ms=cfg.echo_delay_ms
        )
    if not cfg.checkpoint:
        raise SystemExit("icwm serve: give --checkpoint RUN_DIR (or --policy echo to smoke-test)")
    if not os.path.isdir(cfg.checkpoint):
        raise SystemExit(f"icwm serve: checkpoint directory {cfg.checkpoint!r} does not exist")
    from icwm.policy.loading import load_policy  # torch is imported only here

    if cfg.tcp_detector:
        return load_policy(
            cfg.checkpoint, ray_source="clips_geometry", tcp_detector=cfg.tcp_detector,
            geometry_reads=cfg.geometry_reads, geometry_clips=cfg.geometry_clips,
            geometry_outliers=cfg.geometry_outliers,
        )  # fmt: skip
    return load_policy(cfg.checkpoint)


def resolve_api_key(cfg: ServeConfig) -> str | None:
    """--api-key-file, else --api-key (with a warning), else $ICWM_API_KEY, else None."""
    if cfg.api_key_file is not None:
        try:
            with open(cfg.api_key_file, encoding="utf-8") as f:
                key = f.readline().strip()
        except OSError as e:
            raise SystemExit(f"icwm serve: cannot read --api-key-file: {e}") from None
        if not key:
            raise SystemExit(f"icwm serve: --api-key-file {cfg.api_key_file!r} is empty")
        return key
    if cfg.api_key is not None:
        log.warning(
            "--api-key is visible to every user of this machine (ps, /proc); "
            "prefer $ICWM_API_KEY or --api-key-file"
        )
        return cfg.api_key
    return os.environ.get("ICWM_API_KEY") or None


def serve(cfg: ServeConfig) -> None:
    """Websocket policy server: metadata on connect, probe pool per session, action chunks."""
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    options = ServerOptions(
        host=cfg.host,
        port=cfg.port,
        api_key=resolve_api_key(cfg),
        max_message_bytes=int(cfg.max_message_mb * 2**20),
        max_queue=cfg.max_queue,
        max_connections=cfg.max_connections,
        idle_timeout_s=cfg.idle_timeout_s or None,
        max_session_bytes=int(cfg.max_session_mb * 2**20),
        workers=cfg.workers,
        serialize_inference=cfg.serialize_inference,
        max_batch=cfg.max_batch,
        batch_window_ms=cfg.batch_window_ms,
        protocol=cfg.protocol,
        openpi_probes=cfg.openpi_probes,
    )
    server = PolicyServer(build_policy(cfg), options)
    print(
        f"icwm serve: ws://{cfg.host}:{cfg.port} (health: http://{cfg.host}:{cfg.port}/healthz)"
        f"; metadata {server.meta.to_dict()}",
        flush=True,
    )
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C is the normal way to stop
        try:
            asyncio.run(server.serve_forever())
        except OSError as e:  # the bind: port in use, no permission, unknown host
            raise UserError(f"cannot listen on {cfg.host}:{cfg.port} ({e})") from e
