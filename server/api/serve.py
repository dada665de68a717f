"""``flyingball serve``: the API, the page and the 3D view under uvicorn.

Ctrl-C or SIGTERM shut uvicorn down gracefully; the app's lifespan then stops the loop
process, which puts the rig in its safe state first.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

import uvicorn

from server.api.app import ServerConfig, create_app
from server.api.guard import guarded_h11, lan_address

WS_MAX_SIZE = 64 * 1024  # bytes; larger WebSocket frames are refused
#: open connections (HTTP and WebSocket) before uvicorn answers 503; under LimitNOFILE
MAX_CONNECTIONS = 2048
KEEP_ALIVE = 5.0  # s an idle keep-alive connection stays open after a response
MAX_HEAD_BYTES = 16 * 1024  # request line and headers
#: the reverse proxy's address whose X-Forwarded-For is believed; unset: none is
FORWARDED_ENV = "FLYINGBALL_FORWARDED_ALLOW_IPS"


def uvicorn_config(app: object, host: str, port: int) -> uvicorn.Config:
    """The uvicorn settings of the lab: small WebSocket frames, pings that find dead
    clients, bounded connections (per client and in all), a deadline for requests to
    arrive whole, and X-Forwarded-For trusted only from ``FLYINGBALL_FORWARDED_ALLOW_IPS``
    (uvicorn's default trusts it from 127.0.0.1)."""
    forwarded = os.environ.get(FORWARDED_ENV, "").strip()
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level="warning",
        http=guarded_h11(),
        ws_max_size=WS_MAX_SIZE,
        ws_ping_interval=10.0,
        ws_ping_timeout=10.0,
        limit_concurrency=MAX_CONNECTIONS,
        timeout_keep_alive=KEEP_ALIVE,
        h11_max_incomplete_event_size=MAX_HEAD_BYTES,
        proxy_headers=bool(forwarded),
        forwarded_allow_ips=forwarded or None,
    )


def serve(args: argparse.Namespace) -> int:
    shown = lan_address() if args.host in ("0.0.0.0", "::") else args.host
    config = ServerConfig(
        data_dir=Path(args.data_dir),
        rig=args.rig or "sim",
        preset=args.preset,
        viser_host=args.host,
        viser_port=args.viser_port,
        ready_message=f"Flying Ball and Beam lab ready: open http://{shown}:{args.port}/",
    )
    try:
        if args.rig:  # a broken rig config fails here, before anything starts
            from server.rig.config import RigConfig

            RigConfig.load(args.rig)
        app = create_app(config)
    except ValueError as exc:
        print(f"flyingball serve: error: {exc}", file=sys.stderr)
        return 2
    server = uvicorn.Server(uvicorn_config(app, args.host, args.port))
    # uvicorn re-raises SIGTERM and Ctrl-C after its graceful shutdown; SIGTERM's default
    # action would end the process before Python's finalizers release the loop's queues.
    signal.signal(signal.SIGTERM, _exit_cleanly)
    try:
        server.run()
    except (KeyboardInterrupt, SystemExit):
        print("flyingball serve: stopped", file=sys.stderr)
    return 0 if server.started else 1


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)
