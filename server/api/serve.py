"""``flyingball serve``: the API, the page and the 3D view under uvicorn.

The loop process is spawned first, so it imports the control code while this process
imports the web side (two cores, half the wait); the address is printed once the loop
runs, and the 3D view starts after it. Ctrl-C or SIGTERM shut uvicorn down gracefully;
the app's lifespan then stops the loop process, which puts the rig in its safe state
first.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from server.runtime import LAB_CORE_MODULES, LoopProcess

if TYPE_CHECKING:
    import uvicorn

WS_MAX_SIZE = 64 * 1024  # bytes; larger WebSocket frames are refused
#: open connections (HTTP and WebSocket) before uvicorn answers 503; under LimitNOFILE
MAX_CONNECTIONS = 2048
KEEP_ALIVE = 5.0  # s an idle keep-alive connection stays open after a response
MAX_HEAD_BYTES = 16 * 1024  # request line and headers
#: the reverse proxy's address whose X-Forwarded-For is believed; unset: none is
FORWARDED_ENV = "FLYINGBALL_FORWARDED_ALLOW_IPS"


def ready_message(host: str, port: int) -> str:
    """The line that says where to open the lab: on this machine, and from the others on the
    network when the server listens on every address and the machine has a network."""
    from server.api.guard import lan_address

    if host not in ("0.0.0.0", "::"):
        return f"Flying Ball and Beam lab ready: open http://{host}:{port}/"
    here = f"Flying Ball and Beam lab ready: open http://localhost:{port}/ on this machine"
    lan = lan_address()
    if lan == "127.0.0.1":
        return f"{here} (no network address yet, so the other machines cannot reach it)"
    return f"{here}, http://{lan}:{port}/ from the others on the network"


def uvicorn_config(app: object, host: str, port: int) -> uvicorn.Config:
    """The uvicorn settings of the lab: small WebSocket frames, pings that find dead
    clients, bounded connections (per client and in all), a deadline for requests to
    arrive whole, and X-Forwarded-For trusted only from ``FLYINGBALL_FORWARDED_ALLOW_IPS``
    (uvicorn's default trusts it from 127.0.0.1)."""
    import uvicorn

    from server.api.guard import ImpatientWebSockets, guarded_h11

    forwarded = os.environ.get(FORWARDED_ENV, "").strip()
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level="warning",
        http=guarded_h11(),
        ws=ImpatientWebSockets,
        ws_max_size=WS_MAX_SIZE,
        ws_ping_interval=10.0,
        ws_ping_timeout=10.0,
        limit_concurrency=MAX_CONNECTIONS,
        timeout_keep_alive=KEEP_ALIVE,
        h11_max_incomplete_event_size=MAX_HEAD_BYTES,
        proxy_headers=bool(forwarded),
        forwarded_allow_ips=forwarded or None,
    )


def listen(host: str, port: int) -> socket.socket:
    """The page's listening socket, opened before anything else starts: a port in use is a
    clear error at once, and the printed address answers from the moment it is printed
    (connections wait in the backlog until uvicorn serves them)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ValueError(
            f"--host {host} --port {port}: cannot listen there ({exc.strerror})"
        ) from None
    sock.listen(2048)
    return sock


def serve(args: argparse.Namespace) -> int:
    rig = args.rig or "sim"
    try:
        check_rig(rig, args.config)  # a broken rig config fails here, before anything starts
        sock = listen(args.host, args.port)
    except ValueError as exc:
        print(f"flyingball serve: error: {exc}", file=sys.stderr)
        return 2
    loop = LoopProcess(preload=LAB_CORE_MODULES)
    loop.start()  # it imports the control code while this process imports the web side
    gc.disable()  # imports make little garbage: collecting during them cost a tenth of them
    import uvicorn

    from server.api.app import ServerConfig, create_app

    try:
        config = ServerConfig(
            data_dir=Path(args.data_dir),
            rig=rig,
            rig_config=args.config,
            preset=args.preset,
            viser_host=args.host,
            viser_port=args.viser_port,
            loop_process=loop,
        )
        label = _rig_label(rig, config.rig_config)  # the emulated rig's saved one included
        config.ready_message = f"{ready_message(args.host, args.port)} ({label})"
        app = create_app(config)
    except ValueError as exc:
        loop.close()
        sock.close()
        print(f"flyingball serve: error: {exc}", file=sys.stderr)
        return 2
    finally:
        gc.freeze()  # the modules' objects: the collector need not scan them again
        gc.enable()
    server = uvicorn.Server(uvicorn_config(app, args.host, args.port))
    # uvicorn re-raises SIGTERM and Ctrl-C after its graceful shutdown; SIGTERM's default
    # action would end the process before Python's finalizers release the loop's queues.
    signal.signal(signal.SIGTERM, _exit_cleanly)
    try:
        server.run(sockets=[sock])
    except (KeyboardInterrupt, SystemExit):
        print("flyingball serve: stopped", file=sys.stderr)
    return 0 if server.started else 1


def check_rig(rig: str, config: str | None) -> None:
    """``--rig`` and ``--config`` as ``serve`` takes them; raises ``ValueError`` naming the
    flag: the simulated rig, the emulated one (trying ``config`` if given) or a rig
    config file."""
    if rig == "sim" and config is None:
        return  # the default: nothing to read (nor the lab's modules to import for it)
    from server.rig.config import RigConfig
    from server.rigs import RIGS

    if config is not None:
        if rig != "emulated":
            raise ValueError(
                "--config: only with --rig emulated (the real rig's config is --rig CONFIG)"
            )
        RigConfig.load(config)
    elif rig not in RIGS:
        RigConfig.load(rig)


def _rig_label(rig: str, config: str | None) -> str:
    if rig == "sim":
        return "simulated rig"
    if rig == "emulated":
        return f"emulated rig trying {config}, no hardware" if config else "emulated rig"
    return f"real rig of {rig}"


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)
