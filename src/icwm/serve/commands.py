"""``icwm serve``: serve a trained checkpoint (or the echo test policy) over websockets."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
from typing import Literal

from icwm.errors import UserError, check_choice, check_min, check_range
from icwm.serve.server import PolicyServer, ServerOptions


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    checkpoint: str | None = None  # a training run directory (icwm train's output)
    policy: Literal["checkpoint", "echo"] = "checkpoint"  # echo: smoke-test a robot setup
    host: str = "127.0.0.1"  # 0.0.0.0 to accept robots from the network
    port: int = 8000
    api_key: str | None = None  # default: $ICWM_API_KEY if set; clients send X-API-Key
    max_message_mb: float = 32.0
    workers: int = 4
    serialize_inference: bool = True
    echo_obs_mode: Literal["rgb", "keypoints"] = "rgb"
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

    return load_policy(cfg.checkpoint)


def serve(cfg: ServeConfig) -> None:
    """Websocket policy server: metadata on connect, probe pool per session, action chunks."""
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    options = ServerOptions(
        host=cfg.host,
        port=cfg.port,
        api_key=cfg.api_key if cfg.api_key is not None else os.environ.get("ICWM_API_KEY"),
        max_message_bytes=int(cfg.max_message_mb * 2**20),
        workers=cfg.workers,
        serialize_inference=cfg.serialize_inference,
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
